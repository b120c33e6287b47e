# SPDX-License-Identifier: Apache-2.0
"""Applications that run the layers below end to end and write what they produce: the localize
pipeline (images -> fixes -> mixtures -> track -> files), ``kse evaluate`` and the no-fix
diagnosis. Layer 4: the CLI calls these; nothing below imports them."""
