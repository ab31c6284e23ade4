"""icvp-infer: run ICVP stereo matching with ONNX Runtime (no torch needed)."""

__version__ = "0.1.0"
