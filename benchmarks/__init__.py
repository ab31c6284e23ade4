"""icvp-bench: runtime and memory measurement."""

if __name__ != "icvp_infer.benchmarks":  # installed under icvp_infer; not a top-level package
    raise ImportError("this folder is the package icvp_infer.benchmarks: install the project (pip install -e .) and "
                      "import icvp_infer.benchmarks")

