"""icvp-infer: run ICVP stereo matching with OpenVINO or ONNX Runtime (no torch needed).

    from icvp_infer import StereoMatcher
    matcher = StereoMatcher("icvp.onnx")            # OpenVINO on CPU, CUDA where available
    disparity = matcher.predict(left_rgb, right_rgb)   # (H, W) float32 px
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("icvp-infer")  # the one definition is pyproject.toml
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

from .errors import PairWarning  # noqa: E402
from .runtime import (  # noqa: E402
    InputError,
    ModelError,
    Prediction,
    ProviderUnavailableError,
    StereoMatcher,
    left_right_consistent,
)

__all__ = ["InputError", "ModelError", "PairWarning", "Prediction", "ProviderUnavailableError", "StereoMatcher",
           "__version__", "left_right_consistent"]
