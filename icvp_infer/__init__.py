"""icvp-infer: run ICVP stereo matching with ONNX Runtime (no torch needed).

    from icvp_infer import StereoMatcher
    matcher = StereoMatcher("icvp.onnx", providers=("cuda", "cpu"))
    disparity = matcher.predict(left_rgb, right_rgb)   # (H, W) float32 px
"""

__version__ = "0.1.0"

from .runtime import (  # noqa: E402
    InputError,
    ModelError,
    Prediction,
    ProviderUnavailableError,
    StereoMatcher,
    left_right_consistent,
)

__all__ = ["InputError", "ModelError", "Prediction", "ProviderUnavailableError", "StereoMatcher",
           "__version__", "left_right_consistent"]
