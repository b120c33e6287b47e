# SPDX-License-Identifier: Apache-2.0
"""The image front end (paper §III-A): from a folder of images with GPS to fixes and keypoint
matches in the kse dataset format. See docs/frontend.md.

- :mod:`~kse.frontend.manifest` / :mod:`~kse.frontend.geodesy`: the CSV manifest, lat/lon to the
  local plane (azimuthal equidistant at an origin)
- :mod:`~kse.frontend.imagefile`: truncated / corrupt JPEG and PNG files found before decoding
- :mod:`~kse.frontend.features` / :mod:`~kse.frontend.matching`: SIFT + mutual NN + ratio test,
  and the Extractor / Matcher interfaces for learned features
- :mod:`~kse.frontend.retrieval`: VLAD and the cosine top-n index (numpy or faiss)
- :mod:`~kse.frontend.semantics`: label maps (TorchScript segmenter or trainId PNGs)
- :mod:`~kse.frontend.index` / :mod:`~kse.frontend.pipeline`: the reference index, localisation
- :mod:`~kse.frontend.verify`: geometric verification of candidate pairs (USAC/MAGSAC)
- :mod:`~kse.frontend.prior`: the location prior of ``kse localize --prior``
- :mod:`~kse.frontend.parallel`: frames in a thread pool (``--jobs``)
- :mod:`~kse.frontend.hloc`: hloc's features / matches / pairs files
- :mod:`~kse.frontend.layouts` / :mod:`~kse.frontend.exif`: dataset layouts (VPR benchmark
  folders, Mapillary SLS, NetVLAD dbStruct .mat, photos with EXIF GPS) as a Manifest
- :mod:`~kse.frontend.recall`: Recall@N of the retrieval, as VPR benchmarks count it
"""

from __future__ import annotations

from kse.frontend.features import (
    Extractor,
    Features,
    SiftExtractor,
    TorchScriptExtractor,
    XFeatExtractor,
    read_image,
)
from kse.frontend.geodesy import FrameExtentWarning, LocalFrame, heading_from_track
from kse.frontend.index import ReferenceIndex, ReferenceTable, build_index
from kse.frontend.manifest import Manifest, ManifestTraversal, read_manifest, write_manifest
from kse.frontend.matching import Matcher, Matches, MnnRatioMatcher
from kse.frontend.pipeline import (
    QueryResults,
    localize_images,
    reference_traversals,
    results_from_hloc,
    to_traversal,
    write_dataset,
)
from kse.frontend.retrieval import GlobalIndex, Vlad, VladConfig, VladPcaWarning
from kse.frontend.semantics import (
    LabelSource,
    NoLabels,
    PngLabels,
    TorchScriptSegmenter,
    keypoint_classes,
)
from kse.frontend.verify import VerifyConfig, verify_matches

__all__ = [
    "Extractor",
    "Features",
    "FrameExtentWarning",
    "GlobalIndex",
    "LabelSource",
    "LocalFrame",
    "Manifest",
    "ManifestTraversal",
    "Matcher",
    "Matches",
    "MnnRatioMatcher",
    "NoLabels",
    "PngLabels",
    "QueryResults",
    "ReferenceIndex",
    "ReferenceTable",
    "SiftExtractor",
    "TorchScriptExtractor",
    "TorchScriptSegmenter",
    "Vlad",
    "VerifyConfig",
    "VladConfig",
    "VladPcaWarning",
    "XFeatExtractor",
    "build_index",
    "heading_from_track",
    "keypoint_classes",
    "localize_images",
    "read_image",
    "read_manifest",
    "reference_traversals",
    "results_from_hloc",
    "to_traversal",
    "verify_matches",
    "write_dataset",
    "write_manifest",
]
