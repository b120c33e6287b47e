# SPDX-License-Identifier: Apache-2.0
"""The kse file formats and writers: the dataset format (``kse.io.dataset``), atomic writes,
resume checks, and the track outputs (TUM, GeoJSON, ROS 2 bag, plots). Layer 1: imports only the
core (``kse.gmm``, ``kse.dkpm``, ``kse.semantics``, ``kse._core``)."""
