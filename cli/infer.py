"""icvp-infer: disparity from a rectified stereo pair (or folders / globs of pairs; unrectified
with --rectify).

Over 150 lines only for its 40 option declarations with their help text; the pairing lives in
icvp_infer.pairing, the checks and the batch loop in icvp_infer.batch, depth and point clouds in
icvp_infer.geometry, rectification in icvp_infer.rectification.
"""

from __future__ import annotations

import enum
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from icvp_infer.errors import one_line
from icvp_infer.geometry import POINTS_FRAMES
from icvp_infer.runtime import AUTO, SCALE_RANGE

if TYPE_CHECKING:
    from icvp_infer.rectification import StereoRig

from .common import (
    AUTO_SCALES_TEXT,
    ENGINE_HELP_PANEL,
    MaxMemoryOption,
    Precision,
    PrecisionOption,
    ProviderOption,
    Terminated,
    ThreadsOption,
    fail,
    make_app,
    max_memory_option,
    number,
    progress,
    run_app,
    scale_value,
    version_option,
    warnings_as_lines,
)

PROG = "icvp-infer"
#: The panels of --help, by what their options are for.
INPUTS_PANEL = "Inputs and outputs"
MATCHING_PANEL = "Matching"
VIEWS_PANEL = "Confidence, mask and colour views"
DEPTH_PANEL = "Depth and point clouds (with a calibration)"
RECTIFY_PANEL = "Unrectified cameras"
ENGINE_PANEL = ENGINE_HELP_PANEL
CLUSTER_PANEL = "Batches on a cluster"
app = make_app(__doc__)


class Engine(str, enum.Enum):
    local = "local"
    ray = "ray"


PointsFrame = enum.Enum("PointsFrame", {f: f for f in POINTS_FRAMES}, type=str)


@app.command()
def main(
    left: Annotated[str, typer.Argument(
        metavar="LEFT", help="Left image, folder of left images, a glob (quote it), or the left camera's video (one "
                             "pair per frame); with --side-by-side, images or a video that hold both views.")],
    output: Annotated[Path, typer.Option("-o", "--output",
                                         help="Disparity file (.pfm, .png 16-bit KITTI, .npy), or a folder "
                                              "(files named after the left images, or by frame number for a video).",
        rich_help_panel=INPUTS_PANEL)],
    right: Annotated[str | None, typer.Argument(
        metavar="RIGHT", help="Right image, folder, glob or video matching LEFT (none with --side-by-side).")]
    = None,
    side_by_side: Annotated[bool, typer.Option(
        "--side-by-side", help="Each LEFT image holds both views side by side at full resolution (left view in "
                               "the left half), as stereo cameras such as ZED deliver them; no RIGHT.",
        rich_help_panel=INPUTS_PANEL)] = False,
    right_half_first: Annotated[bool, typer.Option(
        "--right-half-first", help="With --side-by-side: the left half holds the right view (a camera that puts the "
                                   "right view first; icvp-infer warns when views look swapped).",
        rich_help_panel=INPUTS_PANEL)] = False,
    model: Annotated[Path | None, typer.Option(
        help="ICVP .onnx graph. Default: $ICVP_MODEL, else the bundled default model (trained on synthetic "
             "scenes; demonstration grade).",
        rich_help_panel=MATCHING_PANEL)] = None,
    provider: ProviderOption = None,
    precision: PrecisionOption = Precision.auto,
    strict_providers: Annotated[bool, typer.Option(
        "--strict-providers", help="Fail instead of falling back when a provider is missing.",
        rich_help_panel=ENGINE_PANEL)]
    = False,
    threads: ThreadsOption = None,
    scale: Annotated[str | None, typer.Option(
        parser=scale_value, metavar="auto|FLOAT",
        help=f"Resize the pair by this factor ({SCALE_RANGE[0]:g} to {SCALE_RANGE[1]:g}) before matching (for "
             "disparities beyond the model's max); output comes back at input size, values rescaled. auto: each "
             f"pair at the largest of {AUTO_SCALES_TEXT} its disparities fit, from a quarter-size match "
             "first (about 1/16 more time).",
        rich_help_panel=MATCHING_PANEL)] = None,
    size: Annotated[str | None, typer.Option(metavar="HxW", help="Resize the pair to HxW before matching.",
        rich_help_panel=MATCHING_PANEL)] = None,
    lr_check: Annotated[float | None, typer.Option(
        parser=number(0.0), metavar="PX",
        help="Left-right consistency threshold in px; inconsistent pixels become invalid (inf in PFM/NPY, 0 in PNG).",
        rich_help_panel=MATCHING_PANEL)]
    = None,
    min_confidence: Annotated[float | None, typer.Option(
        parser=number(0.0, 1.0), metavar="C",
        help="Pixels whose confidence (0..1) is below C become invalid, like --lr-check's; about as selective as "
             "--lr-check 1 at no extra time.",
        rich_help_panel=MATCHING_PANEL)] = None,
    confidence: Annotated[Path | None, typer.Option(
        help="Write the confidence, 0..1 (.pfm/.npy float, .png 16-bit of confidence x 65535; a folder for a "
             "batch).",
        rich_help_panel=VIEWS_PANEL)] = None,
    mask: Annotated[Path | None, typer.Option(help="Write the validity mask (.png; a folder for a batch).",
        rich_help_panel=VIEWS_PANEL)]
    = None,
    color: Annotated[Path | None, typer.Option(
        help="Write a colourised view (.png/.jpg; a folder for a batch; or, for a batch, one video of them all in "
             "order: .mp4, .mov, .m4v, .avi or .mkv).",
        rich_help_panel=VIEWS_PANEL)] = None,
    color_range: Annotated[str | None, typer.Option(
        metavar="MIN:MAX", help="Colour range MIN:MAX in px (default 0 to the model's max disparity over the scale "
                                "the pair was matched at; for a colour video, over --scale, or as given with auto).",
        rich_help_panel=VIEWS_PANEL)] = None,
    color_fps: Annotated[float | None, typer.Option(
        parser=number(0.0, above=True), metavar="FPS",
        help="Frame rate of a --color video (default: the input video's over --frames' step; 10 for "
             "images).",
        rich_help_panel=VIEWS_PANEL)] = None,
    fmt: Annotated[str | None, typer.Option("--format", metavar="pfm|png|npy",
        help="Disparity format of the files in an output folder: pfm (default), png or npy.",
        rich_help_panel=INPUTS_PANEL)] = None,
    max_memory: MaxMemoryOption = None,
    calib: Annotated[Path | None, typer.Option(
        help="Calibration for --depth / --ply: a Middlebury calib.txt or a KITTI calibration (P2/P3; P0/P1 for "
             "grey images); for LEFT/RIGHT globs, a glob with the same wildcards gives each pair its own (e.g. "
             "'mb/*/calib.txt').",
        rich_help_panel=DEPTH_PANEL)] = None,
    focal: Annotated[float | None, typer.Option(metavar="PX", help="Plain calibration: focal length (px).",
        rich_help_panel=DEPTH_PANEL)] = None,
    baseline: Annotated[float | None, typer.Option(metavar="M", help="Plain calibration: baseline (m).",
        rich_help_panel=DEPTH_PANEL)] = None,
    doffs: Annotated[float | None, typer.Option(metavar="PX",
        help="Plain calibration: disparity offset (px, default 0).",
        rich_help_panel=DEPTH_PANEL)] = None,
    cx: Annotated[float | None, typer.Option(metavar="PX",
        help="Plain calibration: principal point x (px, default centre).",
        rich_help_panel=DEPTH_PANEL)]
    = None,
    cy: Annotated[float | None, typer.Option(metavar="PX",
        help="Plain calibration: principal point y (px, default centre).",
        rich_help_panel=DEPTH_PANEL)]
    = None,
    rectify: Annotated[list[Path] | None, typer.Option(
        metavar="FILE",
        help="Rectify each pair first with this OpenCV stereo calibration (YAML/XML/JSON with K1, D1, K2, D2, R, T and "
             "the image size, and distortion_model: fisheye for cv2.fisheye; given twice for stereo_calib's "
             "intrinsics.yml and extrinsics.yml, or for ROS camera_info files, left first; or a Kalibr camchain, "
             "cam0 left and cam1 right; or a KITTI raw calib_cam_to_cam.txt, cameras 02 and 03). Every output is "
             "then of the rectified left view (a vertical rig's turned by 90 degrees), and --depth/--ply use its "
             "calibration.",
        rich_help_panel=RECTIFY_PANEL)] = None,
    rectify_unit: Annotated[str | None, typer.Option(
        metavar="m|cm|mm", help="Unit of an OpenCV --rectify file's T (default m; ROS, Kalibr and KITTI files are "
                                "in metres).",
        rich_help_panel=RECTIFY_PANEL)] = None,
    rectify_cameras: Annotated[str | None, typer.Option(
        metavar="L,R", help="The cameras of a Kalibr camchain or KITTI calib_cam_to_cam.txt to pair, by number, left "
                            "first (default 0,1 for Kalibr; 2,3 for KITTI, its colour pair; 0,1 is KITTI's grey); "
                            "2,1 for an OpenCV file whose camera 2 is the left.",
        rich_help_panel=RECTIFY_PANEL)] = None,
    rectify_alpha: Annotated[float | None, typer.Option(
        parser=number(0.0, 1.0), metavar="A",
        help="How much of the cameras' view --rectify keeps, 0 to 1: 0 (default) only pixels both saw, no black "
             "borders; 1 every pixel, with black borders that are invalid in every output.",
        rich_help_panel=RECTIFY_PANEL)] = None,
    rectified: Annotated[Path | None, typer.Option(
        help="Write the rectified left view, which every output is of (.png/.tif 8 or 16-bit as the input, .jpg; "
             "a folder for a batch).",
        rich_help_panel=RECTIFY_PANEL)] = None,
    rectified_pair: Annotated[Path | None, typer.Option(
        help="Write both rectified views side by side with a green line every 32 rows, to check the calibration: "
             "where it is right, each point lies on one row in both (.png/.tif/.jpg; a folder for a batch).",
        rich_help_panel=RECTIFY_PANEL)]
    = None,
    depth: Annotated[Path | None, typer.Option(
        help="Write depth: .pfm/.npy metres, .png uint16 millimetres (0 = invalid); a folder for a batch.",
        rich_help_panel=DEPTH_PANEL)]
    = None,
    ply: Annotated[Path | None, typer.Option(
        help="Write a coloured point cloud (.ply, binary, metres, left camera frame; see --ply-frame); a folder for "
             "a batch.",
        rich_help_panel=DEPTH_PANEL)]
    = None,
    ply_frame: Annotated[PointsFrame | None, typer.Option(
        help="With --rectify, the frame of --ply's points: rectified (default; the rectified left view's, as ROS "
             "gives them) or camera (the first camera's own, to fuse with extrinsics calibrated to it).",
        rich_help_panel=DEPTH_PANEL)] = None,
    max_depth: Annotated[float | None, typer.Option(
        parser=number(0.0, above=True), metavar="M", help="Depth and points beyond this (m) are invalid.",
        rich_help_panel=DEPTH_PANEL)] = None,
    skip_existing: Annotated[bool, typer.Option(
        "--skip-existing", help="Leave pairs whose outputs all exist (resumes a batch).",
        rich_help_panel=INPUTS_PANEL)]
    = False,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="Print each pair and its outputs (and the pairing problems) without loading the model "
                          "or making any folder.",
        rich_help_panel=INPUTS_PANEL)] = False,
    report_path: Annotated[Path | None, typer.Option(
        "--report", help="Write a batch's outcome as JSON (.json): pairs written, already there, failed with "
                         "the reason, not run; seconds, scale and warnings per pair.",
        rich_help_panel=INPUTS_PANEL)] = None,
    frames: Annotated[str | None, typer.Option(
        metavar="START:STOP[:STEP]", help="The frames of a video to match, by number from 0, STOP not included, as "
                                          "a Python slice: 0:300, ::10 (every 10th), 1200:.",
        rich_help_panel=INPUTS_PANEL)] = None,
    shard: Annotated[str | None, typer.Option(
        metavar="K/N", help="Run part K (from 0) of N of a batch, for N independent jobs (a Slurm array: "
                            "--shard $SLURM_ARRAY_TASK_ID/N); every pair goes to exactly one part.",
        rich_help_panel=CLUSTER_PANEL)] = None,
    engine: Annotated[Engine, typer.Option(
        help="Batch engine: local (this process) or ray (an actor pool on a local or existing Ray cluster; pip "
             "install \"icvp-infer\\[ray]\").",
        rich_help_panel=CLUSTER_PANEL)] = Engine.local,
    workers: Annotated[int | None, typer.Option(
        min=1, metavar="N", help="Ray workers (default: one per GPU, else cores / 4).",
        rich_help_panel=CLUSTER_PANEL)] = None,
    ray_address: Annotated[str | None, typer.Option(
        metavar="HOST:PORT", help="Ray cluster to join (default: $RAY_ADDRESS, else a local Ray for this run).",
        rich_help_panel=CLUSTER_PANEL)] = None,
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Print model, provider and timings.")] = False,
    version: Annotated[bool, version_option(PROG)] = False,
) -> None:
    """Compute disparity for LEFT/RIGHT, e.g. `icvp-infer left.png right.png -o disp.pfm`."""
    from icvp_infer import ModelError, ProviderUnavailableError, StereoMatcher
    from icvp_infer.backends import check_providers
    from icvp_infer.batch import (
        BatchReport,
        Outputs,
        PairOptions,
        check_color_video,
        check_output_suffix,
        check_result_file,
        done,
        is_calibration_glob,
        make_output_folders,
        needs_confidence,
        parse_range,
        parse_shard,
        parse_size,
        plan,
        prepare_pair,
        process_pair,
        run_batch,
        write_color_video,
    )
    from icvp_infer.errors import PAIR_ERRORS, ImageError, InputError, UsageError
    from icvp_infer.geometry import calibration_from_options
    from icvp_infer.io import write_json
    from icvp_infer.models import resolve_model
    from icvp_infer.pairing import is_batch
    from icvp_infer.video import NOT_SHARED_OUT, VIDEO_EXTENSIONS, frame_rate, is_video, parse_frames

    warnings_as_lines(PROG)
    try:  # every input and output is checked before the model is loaded
        if side_by_side and right is not None:
            raise UsageError(f"--side-by-side reads both views from {left}: give no RIGHT (got {right})")
        if right_half_first and not side_by_side:
            raise UsageError("--right-half-first is for --side-by-side images; for two inputs, swap LEFT and RIGHT")
        if not side_by_side and right is None:
            raise UsageError("RIGHT is missing: give the right image, folder or glob (or --side-by-side for images "
                             "that hold both views)")
        model_path, source = resolve_model(model)
        check_providers(provider or None, precision.value)
        if scale is not None and size is not None:
            raise UsageError("give --scale or --size, not both")
        budget = max_memory_option(max_memory)
        rig = rig_from_options(rectify, rectify_unit, rectify_cameras, rectify_alpha)
        each = str(calib) if is_calibration_glob(calib) else None  # one calibration per pair
        calibration = calibration_from_options(None if each else calib, focal=focal, baseline=baseline, doffs=doffs,
                                               cx=cx, cy=cy)
        if each and calibration is not None:
            raise UsageError("give --calib or plain values, not both")
        for flag, value in (("--rectified", rectified), ("--rectified-pair", rectified_pair)):
            if value is not None and rig is None:
                raise UsageError(f"{flag} is of the views --rectify makes: give --rectify too")
        if rig is not None and (each or calibration is not None):
            raise UsageError("--rectify calibrates the rectified views: give no --calib or plain values with it")
        if (depth or ply) and calibration is None and not each and rig is None:
            raise UsageError("--depth and --ply need a calibration: --calib FILE, --focal F --baseline B, or --rectify")
        if not (depth or ply):  # options that would change nothing are a mistake in the command
            if calibration is not None or each:
                raise UsageError("a calibration is for --depth and --ply: give one of them, or no calibration")
            if max_depth is not None:
                raise UsageError("--max-depth limits --depth and --ply: give one of them")
        if ply_frame is not None and (ply is None or rig is None):
            missing = " and ".join(flag for flag, value in (("--ply", ply), ("--rectify", rig)) if value is None)
            raise UsageError("--ply-frame is the frame of --ply's points, which differs from the camera's only with "
                             f"--rectify: give {missing}")
        if color_range is not None and color is None:
            raise UsageError("--color-range is the range of --color: give --color too")
        if color_fps is not None and (color is None or color.suffix.lower() not in VIDEO_EXTENSIONS):
            raise UsageError("--color-fps is the frame rate of a --color video: give --color VIDEO.mp4 too")
        options = PairOptions(scale=scale, size=parse_size(size) if size else None, lr_check=lr_check,
                              min_confidence=min_confidence,
                              color_range=parse_range(color_range) if color_range else None,
                              calibration=calibration, max_depth=max_depth, rectification=rig,
                              points_frame=ply_frame.value if ply_frame else PairOptions.points_frame,
                              right_half_first=right_half_first)
        if engine != Engine.ray and (workers is not None or ray_address is not None):
            raise UsageError("--workers and --ray-address need --engine ray")
        if is_video(left) and (engine == Engine.ray or shard is not None):
            raise UsageError(f"--engine ray and --shard share a video's frames out among processes: {NOT_SHARED_OUT}")
        if engine == Engine.ray and is_batch(left):  # before the model loads and the output folders are made
            from icvp_infer.distributed import (
                RayOptions,
                check_address,
                import_ray,
                run_batch_ray,
                worker_memory_mb,
            )

            import_ray()
            check_address(ray_address)
        part = parse_shard(shard) if shard is not None else None
        if part is not None and not is_batch(left):
            raise UsageError("--shard splits a batch (folders or globs); a single pair is not split")
        if report_path is not None:
            if not is_batch(left):
                raise UsageError("--report is for a batch (folders, globs or a video); one pair's outcome is its exit "
                                 "code")
            check_output_suffix(report_path, (".json",), "report")
            check_result_file(report_path)
        color_video = color if color is not None and color.suffix.lower() in VIDEO_EXTENSIONS else None
        outputs = Outputs(output, mask, None if color_video else color, depth, ply, confidence, rectified,
                          rectified_pair)
        selection = parse_frames(frames) if frames is not None else None
        jobs, problems = plan(left, right, outputs, fmt, calibrations=each, make_folders=False,  # made once the
                              frames=selection)  # model has loaded
        if part is not None:
            jobs, problems = part.take(jobs, problems)
        if color_video is not None:
            if part is not None:
                raise UsageError(f"each --shard part would write {color_video} of its own pairs over the others': "
                                 "make the video once the parts are done, with the same command without --shard "
                                 "and with --skip-existing (it matches nothing anew)")
            check_color_video(color_video, left, jobs)
        if dry_run:
            for job in jobs:
                there = " (all there: left alone)" if skip_existing and done(job) else ""
                views = (f"{job.pair.label} + {job.pair.right}" if job.pair.right else f"{job.pair.label} (side by "
                         "side)")
                typer.echo(f"{views} -> {', '.join(map(str, job.outputs.paths()))}{there}")
            if color_video is not None:
                typer.echo(f"the colour views of all {len(jobs)} pairs -> {color_video}")
            for problem in problems:
                typer.echo(f"{PROG}: would fail: {problem}", err=True)
            typer.echo(f"{len(jobs)} pair{'s' if len(jobs) != 1 else ''} planned" + (f" ({part})" if part else "")
                       + (f", {len(problems)} problem{'s' if len(problems) != 1 else ''}" if problems else ""),
                       err=True)
            raise typer.Exit(1 if problems else 0)
        if engine == Engine.ray and not is_batch(left):
            typer.echo(f"{PROG}: warning: --engine ray runs batches; a single pair runs in this process", err=True)
        prepared = None  # a single pair's views, read before the model loads
        if not is_batch(left) and not (skip_existing and done(jobs[0])):
            try:  # its images, sizes and calibration before the model
                prepared = prepare_pair(jobs[0], options)
            except MemoryError:
                raise ImageError(f"not enough memory to decode the pair of {left}") from None
    except (InputError, ImageError, ModelError, OSError) as exc:  # OSError: a name too long, a folder not searchable
        fail(PROG, one_line(exc), 2 if isinstance(exc, UsageError) else 1)
    wants_confidence = needs_confidence(jobs, options)
    try:
        matcher = StereoMatcher(model_path, providers=provider or None, strict_providers=strict_providers,
                                threads=threads, precision=precision.value, max_memory=budget,
                                confidence=wants_confidence)
    except UsageError as exc:  # a graph without the confidence output
        asked = [flag for flag, value in (("--confidence", confidence), ("--min-confidence", min_confidence))
                 if value is not None]
        fail(PROG, f"{' and '.join(asked)}: {one_line(exc)}", 2)
    except (ModelError, ProviderUnavailableError, ValueError) as exc:
        fail(PROG, one_line(exc))
    try:  # --size is known now; a --scale result depends on each pair's size
        if options.size:
            matcher.check_size(*options.size, f"--size {size.strip()}")
    except InputError as exc:
        fail(PROG, one_line(exc), 2)
    try:
        make_output_folders(jobs, files=(report_path, color_video))
    except InputError as exc:
        fail(PROG, one_line(exc))
    if verbose:
        info = matcher.info
        typer.echo(f"model {model_path} ({source}): variant {info.variant}, max disparity {info.max_disp}, "
                   f"{info.precision}{'' if info.trained else ', UNTRAINED'}, {info.regression}; "
                   f"running on {matcher.describe()}", err=True)
        if rig is not None:
            c = rig.calibration
            typer.echo(f"rectifying {rig.width}x{rig.height} {'fisheye ' if rig.fisheye else ''}pairs with "
                       f"{rig.source}; the rectified views: focal {c.focal:.3f} px, principal point ({c.cx:.3f}, "
                       f"{c.cy:.3f}) px, baseline {c.baseline:.6f} m", err=True)
    if rig is not None and rig.turn:  # every output comes out turned: say so without -v too
        where, way = ("below", "counter-clockwise") if rig.turn > 0 else ("above", "clockwise")
        typer.echo(f"{PROG}: note: the second camera is {where} the first: the rectified views are turned "
                   f"{abs(rig.turn)} degrees {way}, so that it is on the right, and every output is of the turned "
                   "left view", err=True)

    if not is_batch(left):
        if skip_existing and done(jobs[0]):
            typer.echo(f"{PROG}: the outputs of {left} exist, left as they are (--skip-existing)", err=True)
            return
        try:
            seconds, matched_scale = process_pair(matcher, jobs[0], options, prepared)
        except PAIR_ERRORS as exc:
            fail(PROG, one_line(exc))
        if verbose:
            at = f" at scale {matched_scale:.2f}" if matched_scale != 1 else ""
            typer.echo(f"{left}: {seconds:.3f} s{at} -> {jobs[0].outputs.disparity}", err=True)
        return

    tracked = progress(PROG, "matching", verbose)
    # of the colour video, which the matcher does not outlive on Ray: one range for every frame
    colors = options.colors(matcher.max_disp, 1.0 if options.scale in (None, AUTO) else options.scale)
    report = BatchReport()  # filled in as the batch goes: an interrupted run still tells what it did

    def write_report() -> None:
        if report_path is not None:
            try:
                write_json(report_path, report.to_dict())
            except (OSError, ValueError) as exc:
                fail(PROG, f"{one_line(exc)} (the outcome is printed above)")

    def tell() -> None:
        for f in report.failures:
            typer.echo(f"{PROG}: failed: {f}", err=True)
        typer.echo(report.summary(output) + (f" ({part})" if part is not None else ""), err=True)

    try:
        if engine == Engine.ray:
            kwargs = dict(providers=provider or None, strict_providers=strict_providers, precision=precision.value,
                          max_memory=budget)  # run_batch_ray adds confidence=True where the jobs need it
            ray_options = RayOptions(ray_address, workers, threads, kwargs, worker_memory_mb(matcher, jobs, options))
            del matcher  # checked here; each worker loads its own
            try:
                run_batch_ray(str(model_path), jobs, options, ray_options, skip_existing=skip_existing,
                              problems=problems, progress=tracked, report=report)
            except (InputError, RuntimeError) as exc:
                fail(PROG, one_line(exc), 2 if isinstance(exc, UsageError) else 1)
        else:
            run_batch(matcher, jobs, options, skip_existing=skip_existing, problems=problems, progress=tracked,
                      report=report)
    except (KeyboardInterrupt, Terminated) as exc:  # the summary and the report of what was done, then the exit
        report.interrupted(jobs, "terminated" if isinstance(exc, Terminated) else "interrupted")
        if sys.stderr.isatty():
            typer.echo("", err=True)  # past the progress bar's line
        tell()
        write_report()
        raise
    tell()
    video_failed = False
    if color_video is not None:
        fps = color_fps or frame_rate(left, selection)
        try:
            black = write_color_video(color_video, jobs, report, fps, colors,
                                      progress(PROG, "colour video", verbose, unit="frame"), skip_existing)
        except (OSError, ValueError) as exc:
            typer.echo(f"{PROG}: failed: {one_line(exc)}", err=True)
            video_failed = True
        else:
            typer.echo(f"{PROG}: {color_video} exists and no frame was matched anew: left as it is (--skip-existing)"
                       if black is None else f"colour video {color_video}: {len(jobs)} frames at {fps:g} fps"
                       + (f", {black} of them black (not matched)" if black else ""), err=True)
    write_report()
    if not report.ok or video_failed:
        raise typer.Exit(1)


def rig_from_options(files: list[Path] | None, unit: str | None, cameras: str | None = None,
                     alpha: float | None = None) -> StereoRig | None:
    """``--rectify FILE...``, ``--rectify-unit``, ``--rectify-cameras`` and ``--rectify-alpha``
    -> a StereoRig, or None without ``--rectify``."""
    import re

    from icvp_infer.errors import UsageError
    from icvp_infer.rectification import UNITS, StereoRig

    for option, value in (("--rectify-unit", unit), ("--rectify-cameras", cameras), ("--rectify-alpha", alpha)):
        if value is not None and not files:
            raise UsageError(f"{option} is for --rectify's calibration: give --rectify too")
    if unit is not None and unit not in UNITS:
        raise UsageError(f"--rectify-unit must be one of {', '.join(UNITS)}, got {unit!r}")
    pair = None
    if cameras is not None:
        m = re.fullmatch(r"\s*(\d{1,2})\s*,\s*(\d{1,2})\s*", cameras)
        pair = (int(m.group(1)), int(m.group(2))) if m else None
        if pair is None or pair[0] == pair[1]:
            raise UsageError(f"--rectify-cameras must be two different camera numbers L,R (e.g. 0,1), got {cameras!r}")
    return StereoRig.from_files(*files, unit=unit or "m", cameras=pair, alpha=alpha or 0.0) if files else None


def entry() -> None:
    run_app(app, PROG)


if __name__ == "__main__":
    entry()
