# SPDX-License-Identifier: Apache-2.0
"""KSE-Net: the model, its training, checkpoints, the TorchScript predictor, recalibration, ONNX
export, and the VAPOR baseline regressor. Layer 3; importing this package imports nothing (torch
loads with ``kse.net.model``)."""
