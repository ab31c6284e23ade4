"""Command-line tools (thin Typer apps over the library)."""

if __name__ != "icvp_infer.cli":  # installed under icvp_infer; not a top-level package
    raise ImportError("this folder is the package icvp_infer.cli: install the project (pip install -e .) and "
                      "import icvp_infer.cli")

