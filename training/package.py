"""Package a trained checkpoint (any preset) as the bundled default model.

    python -m training.package runs/tiny/last.pt [--max-disp 192] [--regression-window 4 --confidence]
    python -m training.package --reexport [--regression-window 4 --confidence]   # same weights, current graph
    ... [--float16-weights]   # weights rounded to float16 in both files (a preset over 10 MB in float32)

Writes into this checkout's ``icvp_infer/models/`` (never an installed copy): the checkpoint
in the authors' format (weights only, no optimizer), its validated fp32 ONNX export with
training metadata, and a JSON card. ``--reexport`` exports the bundled checkpoint again (after
a change of the exported graph's form) with the training record of its card, storing the
weights as the bundled checkpoint does.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from icvp_infer import metadata as meta
from icvp_infer.export import GraphOptions, export_onnx, float16_state_dict, load_checkpoint, output_names, sha256_file
from icvp_infer.export.checkpoint import extract_state_dict, read_checkpoint
from icvp_infer.models import DEFAULT_CARD_NAME, DEFAULT_CHECKPOINT_NAME, DEFAULT_MODEL_NAME

from .train import training_so_far
from .validate import Subset, ValidationSet, scenes

#: The generated scenes the bundled model's int8 scales are calibrated on (precision int8,
#: ``icvp_infer.int8``): the validation set's three kinds at its guard size, from seeds no
#: training run or validation set uses.
INT8_CALIBRATION = ValidationSet(subsets=(Subset("layered", 8, 61_000_001),
                                          Subset("objects", 8, 61_000_002, large_plain=1.0),
                                          Subset("driving", 8, 61_000_003, driving=1.0)))

#: The checkout's model folder, whatever copy of icvp_infer is installed.
MODELS_DIR = Path(__file__).resolve().parents[1] / "icvp_infer" / "models"
CARD_PATH = MODELS_DIR / DEFAULT_CARD_NAME

def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path, nargs="?")
    p.add_argument("--reexport", action="store_true", help="export the bundled checkpoint again")
    p.add_argument("--max-disp", type=int, default=192)
    p.add_argument("--regression-window", type=int, default=0,
                   help="0: the authors' soft-argmax; R > 0: soft-argmax within R px of the argmax")
    p.add_argument("--confidence", action="store_true",
                   help="add the confidence output (GraphOptions.confidence; needs --regression-window)")
    p.add_argument("--float16-weights", action="store_true",
                   help="store the weights rounded to float16 in the checkpoint and the ONNX file (compute stays "
                        "float32); --reexport takes this from the bundled checkpoint")
    p.add_argument("--note", default="", help="how the run went (restarts, generator changes), for the card")
    args = p.parse_args()
    if args.reexport == (args.checkpoint is not None):
        p.error("give a CHECKPOINT or --reexport")
    pt_path = MODELS_DIR / DEFAULT_CHECKPOINT_NAME
    if args.reexport:
        if args.float16_weights:
            p.error("--reexport stores the weights as the bundled checkpoint does; --float16-weights is for a new one")
        training = json.loads(CARD_PATH.read_text())["training"]
    else:
        training = package_checkpoint(args.checkpoint, args.note, pt_path, args.float16_weights)
    export_bundled(pt_path, training, args.max_disp, GraphOptions(regression_window=args.regression_window,
                                                                  confidence=args.confidence))


def is_float16(pt_path: Path) -> bool:
    """Whether the checkpoint's weights are stored as float16."""
    sd = extract_state_dict(read_checkpoint(pt_path))
    return all(v.dtype == torch.float16 for v in sd.values() if v.is_floating_point())


def package_checkpoint(checkpoint: Path, note: str, pt_path: Path, float16_weights: bool = False) -> dict:
    """Write the trainer's checkpoint's weights to ``pt_path`` in the authors' format (rounded
    to float16 with ``float16_weights``); returns its training record."""
    raw = torch.load(checkpoint, map_location="cpu", weights_only=True)
    log_path = checkpoint.parent / "log.txt"
    log = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    so_far = training_so_far(raw)  # a fine-tune counts the run(s) it started from
    val = [entry["val_epe"] for entry in log if "val_epe" in entry]
    train_args = raw.get("train_args", {})
    training = {
        "data": "procedural scenes (training/scenes.py): z-buffered slanted planes with scikit-image photographs, "
                "procedural, untextured, low-contrast and glossy textures; thin strips, see-through shapes, thin "
                "branches and fine lattices up to the full max disparity; driving layouts; per-view photometry; "
                "never the held-out test pairs",
        "steps": so_far["steps"], "wall_minutes": round(so_far["elapsed_s"] / 60, 1),
        "hardware": "2-core CPU, shared with other work at times", "note": note,
        "args": train_args, "final_val_epe_px": val[-1] if val else None,
        "loss": loss_description(train_args), "optimizer": "Adam, grad-clip 0.1",
    }
    weights = float16_state_dict(raw["model_state_dict"]) if float16_weights else raw["model_state_dict"]
    torch.save({"model_state_dict": weights, "epoch": raw.get("step", 0), "training": training}, pt_path)
    return training


def loss_description(train_args: dict[str, str]) -> str:
    """The loss of the trainer's last run, from its saved arguments (stored as strings)."""
    weight = float(train_args.get("distribution_loss", 0))
    if not weight:
        return "smooth L1"
    return f"smooth L1 + {weight:g} x cross-entropy to a Laplace target at the ground truth (distribution_loss)"


def export_bundled(pt_path: Path, training: dict, max_disp: int, options: GraphOptions) -> None:
    """The validated ONNX export of ``pt_path`` with its training record, calibrated for
    precision int8 (``INT8_CALIBRATION``), and the card; the ONNX file stores the weights as the
    checkpoint does (float16 or float32)."""
    model = load_checkpoint(pt_path, max_disp=max_disp, options=options)
    calibration = [(left, right) for kind in scenes(INT8_CALIBRATION).values() for left, right, _ in kind]
    report = export_onnx(model, MODELS_DIR / DEFAULT_MODEL_NAME, float16_weights=is_float16(pt_path),
                         source_sha256=sha256_file(pt_path),
                         extra_metadata={meta.TRAINING_INFO: json.dumps(training)}, int8_calibration=calibration,
                         int8_source=f"{len(calibration)} generated {INT8_CALIBRATION.size} scenes "
                                     "(training/package.py INT8_CALIBRATION)")
    print(report.summary())
    card = {"model": DEFAULT_MODEL_NAME, "checkpoint": pt_path.name, "variant": model.cfg.name,
            "max_disp": max_disp, "regression": report.regression, "outputs": output_names(options),
            "weights": report.weights,
            "training": training,
            "statement": "demonstration-grade model trained on synthetic scenes; for benchmark accuracy "
                         "bring ICVP weights trained on real data"}
    CARD_PATH.write_text(json.dumps(card, indent=2) + "\n")


if __name__ == "__main__":
    main()
