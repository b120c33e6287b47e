# SPDX-License-Identifier: Apache-2.0
"""kse: calibrated Gaussian-mixture uncertainty for image-based vehicle localization.

The C++ core (``kse._core``) holds the mixture maths, the D_kpm builder and the filters; the
Python package adds KSE-Net (PyTorch), the simulator, the image front end and the experiments.
Importing ``kse`` does not import torch; ``kse.load_model`` (kse.net.predictor.load_model, a lazy
attribute of the package) and ``kse.net.model`` and friends do, on first use.
"""

from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path
from pkgutil import extend_path
from typing import TYPE_CHECKING, Any

# A developer build puts _core in <build>/python/kse; with PYTHONPATH=python:<build>/python the
# package spans both folders (an installed wheel has everything in one).
__path__ = extend_path(__path__, __name__)


# Only this folder and the first other one that holds the compiled _core: an installed kse further
# down sys.path (a wheel in the same venv) must not lend modules that this version moved or removed.
def _has_core(folder: str) -> bool:
    return any((Path(folder) / f"_core{s}").exists() for s in EXTENSION_SUFFIXES)


if not _has_core(__path__[0]):
    __path__ = __path__[:1] + [d for d in __path__[1:] if _has_core(d)][:1]
else:
    __path__ = __path__[:1]

from kse import _moved  # noqa: E402
from kse import dkpm as _dkpm  # noqa: E402
from kse import gmm as _gmm  # noqa: E402
from kse._core import NumericalError, __version__  # noqa: E402
from kse.dkpm import *  # noqa: E402, F403
from kse.gmm import *  # noqa: E402, F403
from kse.track import filters as _filters  # noqa: E402
from kse.track.filters import *  # noqa: E402, F403

_moved.install()

if TYPE_CHECKING:
    from kse.net.predictor import load_model as load_model

# load_model is left out of __all__: ``from kse import *`` would import torch.
__all__ = [
    "NumericalError",
    "__version__",
    *_gmm.__all__,
    *_filters.__all__,
    *_dkpm.__all__,
]


def __getattr__(name: str) -> Any:
    """``kse.load_model`` (kse.net.predictor.load_model): imports torch on first use only."""
    if name == "load_model":
        from kse.net.predictor import load_model

        globals()[name] = load_model
        return load_model
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), "load_model"})
