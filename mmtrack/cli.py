"""The ``mmtrack`` command line: parse, call the library, print.

User errors (bad flags, bad files, mismatched inputs) print one line on stderr
and exit with status 2; no traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from mmtrack.errors import MmtrackError, hint

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (argparse prints the usage block too)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


class _VersionAction(argparse.Action):
    """``--version``, with the version looked up only when asked for (it costs start-up otherwise)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        import mmtrack

        print(f"mmtrack {mmtrack.__version__}")
        parser.exit()


def _stereo_input_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--rig", required=True, help="rig.yaml, an OpenCV FileStorage stereo file, or a ROS camera_info folder"
    )
    parser.add_argument("--left", help="left video, image folder, quoted glob, ROS 2 BAG:/topic, or a camera: "
                                       "/dev/video0, an index, or play:FOLDER (a recording played live)")
    parser.add_argument("--right", help="right input, as --left")
    parser.add_argument("--stereo", metavar="DEVICE",
                        help="one camera delivering both views side by side (instead of --left/--right)")
    parser.add_argument("--stamps", help="CSV with columns frame,t (mid-exposure seconds)")
    parser.add_argument("--fps", type=float, help="frame rate when there are no stamps and the input has none")
    parser.add_argument("--config", help="tracker.yaml with settings (see tracker.yaml in the repository)")
    parser.add_argument("--record", metavar="DIR",
                        help="also write the frames and their stamps as a recording folder, as they arrive")


# --------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------
def cmd_calibrate(args: argparse.Namespace) -> int:
    from mmtrack.calibrate import Board, calibrate_stereo
    from mmtrack.io.rig_files import save_rig
    from mmtrack.io.sources import list_images

    _check_board_numbers(args)
    cols, rows = Board.parse_size(args.board)
    kind = "charuco" if args.charuco else "chessboard"
    board = Board(kind, cols, rows, args.square, marker=args.marker or 0.0, dictionary=args.dictionary)
    lefts, rights = list_images(args.left), list_images(args.right)
    if len(lefts) != len(rights):
        raise MmtrackError(f"{args.left} has {len(lefts)} images but {args.right} has {len(rights)}")
    result = calibrate_stereo(list(zip(lefts, rights, strict=True)), board)
    print(result.summary())
    comment = (
        f"mmtrack calibrate: {len(result.used)} of {len(result.pairs)} pairs, {kind} {args.board}, "
        f"square {args.square} m\nstereo RMS {result.rms:.4f} px, baseline {result.rig.baseline:.5f} m"
    )
    save_rig(result.rig, args.out, comment=comment)
    print(f"wrote {args.out}")
    return 0


def _check_board_numbers(args: argparse.Namespace) -> None:
    """A board's sizes (and a print's resolution) must be finite, and the square and dpi positive."""
    for name in ("square", "marker", "margin", "dpi"):
        value = getattr(args, name, None)
        if value is None:
            continue
        at_least = "positive" if name in ("square", "dpi") else "non-negative"
        if not math.isfinite(value) or value < 0 or (at_least == "positive" and value == 0):
            raise MmtrackError(f"--{name} must be a {at_least} finite number, got {value}")


def cmd_board(args: argparse.Namespace) -> int:
    import cv2

    from mmtrack.calibrate import Board, render_board

    _check_board_numbers(args)
    cols, rows = Board.parse_size(args.board)
    kind = "charuco" if args.charuco else "chessboard"
    board = Board(kind, cols, rows, args.square, marker=args.marker or 0.0, dictionary=args.dictionary)
    image = render_board(board, dpi=args.dpi, margin_m=args.margin)
    if not cv2.imwrite(args.out, image):
        raise MmtrackError(f"{args.out}: cannot write the image (is the folder there and the suffix .png?)")
    width_mm = image.shape[1] / args.dpi * 25.4
    height_mm = image.shape[0] / args.dpi * 25.4
    print(f"wrote {args.out}: {image.shape[1]}x{image.shape[0]} px, print at {args.dpi:g} dpi = "
          f"{width_mm:.1f} x {height_mm:.1f} mm (check one square measures {args.square * 1000:g} mm)")
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    from mmtrack.sim.testbed import get_scenario, scenarios

    if args.list:
        for name, factory in scenarios().items():
            print(f"{name}  {factory().description}")
        return 0
    if not args.scenario or not args.out:
        raise MmtrackError("give a SCENARIO and --out DIR (or --list)")
    from mmtrack.sim.record import write_recording

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise MmtrackError(f"--out {args.out}: exists and is not a folder (a recording is a folder)")
    scenario = get_scenario(args.scenario)
    count = scenario.frames if args.frames is None else min(args.frames, scenario.frames)
    progress = _Progress(count)
    try:
        out = write_recording(scenario, args.out, seed=args.seed, frames=args.frames, rgb=not args.no_rgb,
                              progress=progress.step)
    finally:
        progress.close()
    print(f"wrote {out}: {count} stereo frames of '{scenario.name}' (seed {args.seed})")
    print(f"track it: mmtrack track --rig {out}/rig.yaml --bodies {out}/bodies.yaml --left {out}/left "
          f"--right {out}/right --stamps {out}/stamps.csv --out poses.csv")
    return 0


class _Progress:
    """A progress bar on stderr when it is a terminal; silent otherwise."""

    def __init__(self, total: int | None) -> None:
        self.total = total
        self.enabled = sys.stderr.isatty()
        self.start = time.perf_counter()

    def step(self, done: int) -> None:
        if not self.enabled or done % 10:
            return
        rate = done / max(time.perf_counter() - self.start, 1e-9)
        if self.total:
            filled = int(30 * min(done, self.total) / self.total)
            bar = "#" * filled + "-" * (30 - filled)
            left = max(self.total - done, 0) / max(rate, 1e-9)
            sys.stderr.write(f"\r[{bar}] {done}/{self.total} frames  {rate:.0f} fps  ~{left:.0f} s left")
        else:
            sys.stderr.write(f"\r{done} frames  {rate:.0f} fps")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _load_tracking_inputs(args: argparse.Namespace, with_bodies: bool, before_cameras=None):
    """(config, rig, bodies, source) of a tracking command. ``before_cameras(config, rig, bodies)`` is called
    just before live cameras are opened (not for recordings)."""
    from mmtrack.bodies import load_bodies
    from mmtrack.config import load_config
    from mmtrack.io.capture import LiveStereoSource, is_live, open_live
    from mmtrack.io.rig_files import load_rig
    from mmtrack.io.sources import StereoSource

    config = load_config(args.config)
    rig = load_rig(args.rig)
    bodies = load_bodies(args.bodies, config.identification.distance_tolerance) if with_bodies else []
    source: StereoSource | LiveStereoSource
    if args.stereo is not None or is_live(args.left) or is_live(args.right):
        if args.stereo is not None and (args.left or args.right):
            raise MmtrackError("give --stereo DEVICE or --left and --right, not both")
        if args.stamps:
            raise MmtrackError("--stamps is for recordings; live frames are stamped when they are captured")
        camera = config.camera if args.fps is None else dataclasses.replace(config.camera, fps=_positive_fps(args))
        if before_cameras is not None:
            before_cameras(config, rig, bodies)
        source = open_live(args.left, args.right, args.stereo, camera, rig.image_size)
    else:
        if not args.left or not args.right:
            raise MmtrackError("give --left and --right (recordings or cameras), or --stereo DEVICE")
        fps = _positive_fps(args) if args.fps is not None else None
        source = StereoSource(args.left, args.right, stamps=args.stamps, fps=fps,
                              pair_window=config.camera.pair_window)
    return config, rig, bodies, source


def _positive_fps(args: argparse.Namespace) -> float:
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise MmtrackError(f"--fps must be a positive finite frame rate, got {args.fps}")
    return float(args.fps)


@contextlib.contextmanager
def _frames_of(source, args: argparse.Namespace, rig):
    """The source's frames, recorded as they pass when --record is given; live cameras stopped at the end."""
    from mmtrack.io.recording import RecordingWriter

    # written in a thread of its own: encoding a pair takes ~20 ms, which live cameras would lose frames to
    recorder = RecordingWriter(args.record, rig, background=True) if args.record else None

    def frames():
        for frame in source:
            if recorder is not None:
                recorder.write(frame)
            yield frame

    try:
        yield frames()
    finally:
        if hasattr(source, "close"):
            source.close()
        if recorder is not None:
            recorder.close()


def _stop_live(source) -> None:
    """Ctrl-C is how a live run ends: outputs are closed and summed up as at the end of a recording.
    On a recording it interrupts (exit 130)."""
    if not getattr(source, "live", False):
        raise KeyboardInterrupt
    sys.stderr.write("\nstopped (Ctrl-C)\n")


def _report_source(source, args: argparse.Namespace) -> None:
    """What the input lost on the way: capture drops and frames without a partner (live), pairing (bags)."""
    stats = getattr(source, "stats", None)
    if stats is not None:
        line = stats.summary()
        (hint(args.left or args.stereo, line) if stats.lost or any(c.stopped for c in stats.cameras)
         else print(line, file=sys.stderr))
    pairing = getattr(source, "pairing", None)
    if pairing is not None and (pairing.unpaired_left or pairing.unpaired_right or pairing.out_of_order):
        hint(args.left, f"paired by stamp: {pairing.summary()}")


def cmd_track(args: argparse.Namespace) -> int:
    from mmtrack.io.pose_formats import open_pose_writer
    from mmtrack.io.poses import STDOUT, PoseWriter
    from mmtrack.tracker import Tracker

    if args.out is None and not args.publish and args.view is None:
        raise MmtrackError("give --out FILE (or --out - for standard output), --publish, --view, or several")
    def with_estimate(config):
        if args.estimate is None:
            return config
        return dataclasses.replace(config, smoother=dataclasses.replace(config.smoother, estimate=args.estimate))

    tracker: Tracker | None = None
    publish_kinds = list(dict.fromkeys(args.publish or []))  # each once, in the order given
    with contextlib.ExitStack() as outputs:
        sinks: list[PoseWriter] = []
        viewer = None

        def open_slow_outputs(config, bodies) -> None:
            # before live cameras: DDS takes ~0.3 s to start, and the cameras' first frames would wait for it
            nonlocal viewer
            names = [b.name for b in bodies]
            if publish_kinds:
                from mmtrack.io.publish import open_publisher
            for kind in publish_kinds:
                publisher = open_publisher(kind, names, config.publish)
                outputs.callback(publisher.close)
                sinks.append(publisher)
            if args.view is not None:
                from mmtrack.viewer import RerunViewer

                viewer = RerunViewer(bodies, config.detection, save=args.view or None)
                outputs.callback(viewer.close)

        def before_cameras(config, rig, bodies) -> None:
            # live cameras would drop their first frames while the compiled kernels load on their first calls
            nonlocal tracker
            tracker = Tracker(rig, bodies, with_estimate(config))
            tracker.warm_up()
            open_slow_outputs(config, bodies)

        config, rig, bodies, source = _load_tracking_inputs(args, with_bodies=True, before_cameras=before_cameras)
        config = with_estimate(config)
        if tracker is None:  # a recording: nothing to warm up before, nor to start outputs ahead of
            tracker = Tracker(rig, bodies, config)
            open_slow_outputs(config, bodies)
        if args.out is not None:  # opened once the cameras are: a camera that fails leaves no empty pose file
            writer = open_pose_writer(args.out, [b.name for b in bodies], args.format, config.publish)
            outputs.callback(writer.close)
            sinks.insert(0, writer)
        frames = tracked = 0
        progress = _Progress(source.count)
        start = time.perf_counter()
        warned_clutter = False
        frame_stream = outputs.enter_context(_frames_of(source, args, rig))
        current = {}

        def remembered(frames):
            for frame in frames:
                current["frame"] = frame
                yield frame

        try:
            # the viewer shows each frame with its estimates, so it needs them in step (not pipelined)
            for index, estimates in tracker.track(remembered(frame_stream), pipelined=False if viewer else None):
                for sink in sinks:
                    sink.write(estimates)
                measurement = tracker.last_measurement
                if viewer is not None:
                    frame = current["frame"]
                    viewer.log(frame.t, frame.left, frame.right, measurement, estimates)
                clutter = max(measurement.blobs_left.cluttered, measurement.blobs_right.cluttered) if measurement else 0
                if clutter and not warned_clutter:
                    warned_clutter = True
                    hint(args.left, f"frame {index} has {clutter} candidate blobs (more than "
                                    f"detection.cluttered_blobs = {config.detection.cluttered_blobs}): such frames "
                                    f"are measured by centroids, the brightest {config.detection.max_blobs} kept")
                frames = max(frames, index + 1)
                tracked += sum(1 for e in estimates if e.valid)
                progress.step(frames)
        except KeyboardInterrupt:
            _stop_live(source)
        finally:
            progress.close()
    elapsed = time.perf_counter() - start
    _report_source(source, args)
    fraction = tracked / max(frames * len(bodies), 1)
    if frames and tracked == 0:
        hint(args.out or args.left, f"no body was tracked in any of the {frames} frames: check the rig, the bodies "
                                    "and the exposure (mmtrack markers shows what is detected)")
    written = [str(p) for sink in sinks for p in getattr(sink, "paths", [])]
    written += [f"--publish {kind}" for kind in publish_kinds]
    written += [f"--record {args.record}"] if args.record else []
    written += [f"--view {viewer.path or 'rerun viewer'}"] if viewer is not None else []
    summary = (f"{frames} frames, {len(bodies)} bodies, tracked {100 * fraction:.1f}% of body-frames, "
               f"{frames / max(elapsed, 1e-9):.0f} frames/s -> {', '.join(written) or 'standard output'}")
    print(summary, file=sys.stderr if args.out == STDOUT else sys.stdout)
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    args.view = args.save or ""
    args.out, args.publish, args.format, args.estimate = None, None, None, None
    return cmd_track(args)


def cmd_markers(args: argparse.Namespace) -> int:
    from mmtrack.io.markers import MarkerCsvSink
    from mmtrack.marker_tracks import MarkerTracker
    from mmtrack.pipeline import FramePipeline

    config, rig, _, source = _load_tracking_inputs(args, with_bodies=False)
    pipeline = FramePipeline(rig, [], config)
    identities = MarkerTracker(config.markers.process_noise, gate_m=config.markers.gate_m) \
        if config.markers.persistent_ids else None
    frames = 0
    progress = _Progress(source.count)
    start = time.perf_counter()
    with MarkerCsvSink(args.out) as out, _frames_of(source, args, rig) as frame_stream:
        try:
            for frame in frame_stream:
                _, _, _, points = pipeline.markers(frame.left, frame.right)
                out.write(frame.t, frame.index, points,
                          identities.update(points.points, frame.t) if identities else None)
                frames += 1
                progress.step(frames)
        except KeyboardInterrupt:
            _stop_live(source)
        finally:
            progress.close()
    rows = out.rows
    elapsed = time.perf_counter() - start
    _report_source(source, args)
    print(f"{frames} frames, {rows} markers ({rows / max(frames, 1):.2f} per frame), "
          f"{frames / max(elapsed, 1e-9):.0f} frames/s -> {args.out}")
    return 0


def cmd_bodies_define(args: argparse.Namespace) -> int:
    from mmtrack.bodies import check_distinguishable, load_bodies, save_bodies
    from mmtrack.body_calibration import define_body, sight_markers

    frame: tuple[int, int, int] | None = None
    if args.frame is not None:
        try:
            numbers = [int(v) for v in args.frame.split(",")]
        except ValueError:
            numbers = []
        if len(numbers) != 3:
            raise MmtrackError(f"--frame takes three marker numbers A,B,C, got {args.frame!r}")
        frame = (numbers[0], numbers[1], numbers[2])
    if args.diameter is not None and not (math.isfinite(args.diameter) and 0 < args.diameter < 1):
        raise MmtrackError(f"--diameter must be a positive number of metres below 1, got {args.diameter}")
    config, rig, _, source = _load_tracking_inputs(args, with_bodies=False)
    existing = []
    if args.append and Path(args.out).exists():
        existing = load_bodies(args.out, config.identification.distance_tolerance)
    elif not args.append and Path(args.out).exists():
        raise MmtrackError(f"{args.out}: exists; give --append to add the body to it, or another --out")
    for body in existing:
        if body.name == args.name or body.id == args.id:
            raise MmtrackError(f"{args.out}: already has a body named '{body.name}' with id {body.id}")
    with _frames_of(source, args, rig) as frames:
        sightings = sight_markers(frames, rig, config)
    defined = define_body(sightings, args.name, args.id, float(rig.left.K[0, 0]), frame=frame,
                          diameter=args.diameter, marker_type=args.marker_type,
                          tolerance=config.identification.distance_tolerance)
    check_distinguishable([*existing, defined.body], config.identification.distance_tolerance, args.out)
    body = defined.body
    print(f"{len(sightings)} frames; the {len(body)} markers seen together most often (by identity, markers x "
          f"frames: {', '.join(f'{m}x{n}' for m, n in defined.set_counts)}) form the body in {defined.frames} frames")
    assert body.marker_sigma is not None  # define writes every marker's
    for i, (marker, sigma) in enumerate(zip(body.markers, body.marker_sigma, strict=True)):
        print(f"  marker {i}: [{marker[0]:+.5f}, {marker[1]:+.5f}, {marker[2]:+.5f}] m  "
              f"sigma [{', '.join(f'{1e3 * v:.3f}' for v in sigma)}] mm")
    print(f"  marker diameter {1e3 * body.marker_diameter:.1f} mm ({'given' if args.diameter else 'from the blobs'})")
    save_bodies([*existing, body], args.out)
    print(f"wrote {args.out}: body '{body.name}' (id {body.id}){' appended' if existing else ''}")
    return 0


def _bodies_to_refine(args: argparse.Namespace, config):
    from mmtrack.bodies import load_bodies

    bodies = load_bodies(args.bodies, config.identification.distance_tolerance)
    if args.name is None:
        return bodies, bodies
    chosen = [b for b in bodies if b.name == args.name]
    if not chosen:
        raise MmtrackError(f"{args.bodies}: no body named '{args.name}' (it has: {', '.join(b.name for b in bodies)})")
    return bodies, chosen


def cmd_bodies_refine(args: argparse.Namespace) -> int:
    import numpy as np

    from mmtrack.bodies import check_distinguishable, save_bodies
    from mmtrack.body_calibration import observe_body, refine_body

    config, rig, _, source = _load_tracking_inputs(args, with_bodies=False)
    bodies, chosen = _bodies_to_refine(args, config)
    with _frames_of(source, args, rig) as frames:
        recording = list(frames)
    refined = {}
    for body in chosen:
        result = refine_body(observe_body(recording, rig, body, config, args.tolerance), rig, body, config)
        refined[body.name] = result.body
        print(f"body '{body.name}': {result.frames} of {len(recording)} frames; reprojection RMS "
              f"{result.rms_before:.4f} px with the file's markers -> {result.rms_after:.4f} px refined "
              f"(chi-square per degree of freedom {result.chi2_per_dof:.2f})")
        if result.chi2_per_dof > 4.0:
            hint(args.left, f"body '{body.name}': the refined fit leaves residuals {np.sqrt(result.chi2_per_dof):.1f}x "
                            "the detections' sigmas (calibration error, blur): the sigmas written are scaled by it; "
                            f"on a real rig set smoother.pixel_sigma_floor to about {result.rms_after:.2f}")
        worst = 1e3 * float(np.linalg.norm(result.correction_sigma, axis=1).max())
        if worst > 0.2:
            hint(args.left, f"body '{body.name}': a marker is known only to {worst:.2f} mm: the recording did not "
                            "turn the body enough (record it turning through 30 degrees or more)")
        for i, (correction, sigma) in enumerate(zip(result.correction, result.correction_sigma, strict=True)):
            print(f"  marker {i}: moved [{', '.join(f'{1e3 * v:+.3f}' for v in correction)}] mm "
                  f"(|{1e3 * np.linalg.norm(correction):.3f}| mm, sigma [{', '.join(f'{1e3 * v:.3f}' for v in sigma)}]"
                  f" mm), seen in {result.seen[i]} frames")
    out = [refined.get(b.name, b) for b in bodies]
    check_distinguishable(out, config.identification.distance_tolerance, args.out)
    save_bodies(out, args.out)
    print(f"wrote {args.out}")
    return 0


def cmd_bodies_check(args: argparse.Namespace) -> int:
    import numpy as np

    from mmtrack.body_calibration import check_body, observe_body

    config, rig, _, source = _load_tracking_inputs(args, with_bodies=False)
    _, chosen = _bodies_to_refine(args, config)
    with _frames_of(source, args, rig) as frames:
        recording = list(frames)
    flagged = 0
    for body in chosen:
        observations = observe_body(recording, rig, body, config, args.tolerance)
        checks = check_body(observations, rig, body, config)
        print(f"body '{body.name}': found in {len(observations)} of {len(recording)} frames")
        for c in checks:
            if c.correction is None or c.sigma is None:
                where = "not found where the file puts it"
            else:
                where = (f"off by [{', '.join(f'{1e3 * v:+.3f}' for v in c.correction)}] mm "
                         f"(|{1e3 * np.linalg.norm(c.correction):.3f}| mm, "
                         f"sigma {1e3 * np.linalg.norm(c.sigma):.3f} mm)")
            mark = {"ok": "ok", "moved": "MOVED", "missing": "MISSING (fell off, or moved beyond the tolerance)"}
            print(f"  marker {c.marker}: {mark[c.verdict]:<8s} seen in {100 * c.seen_fraction:5.1f}% of its "
                  f"body's frames, {where}")
            flagged += c.verdict != "ok"
    if flagged:
        hint(args.bodies, f"{flagged} marker(s) disagree with the recording: refine the body "
                          "(mmtrack bodies refine) or repair it")
    return 0


def cmd_testbed_mocap(args: argparse.Namespace) -> int:
    from mmtrack.testbed.natnet import NatNetClient, NatNetRecorder

    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise MmtrackError(f"--seconds must be a positive number, got {args.seconds}")
    client = NatNetClient(args.server, args.command_port, args.multicast, args.data_port, args.local)
    description = client.connect()
    recorder = NatNetRecorder(args.out)
    client.on_frame(recorder.write)
    names = ", ".join(f"{name} ({body_id})" for body_id, name in sorted(client.names.items())) or "none defined"
    print(f"{description.application} {'.'.join(map(str, description.server_version))} at {client.address}, "
          f"NatNet {'.'.join(map(str, description.natnet_version[:2]))}; rigid bodies: {names}", file=sys.stderr)
    client.start()
    try:
        end = None if args.seconds is None else time.monotonic() + args.seconds
        while (end is None or time.monotonic() < end) and recorder.error is None:
            time.sleep(0.05)
    except KeyboardInterrupt:
        sys.stderr.write("\nstopped (Ctrl-C)\n")
    finally:
        client.close()
        recorder.close()
    if recorder.error is not None:
        raise recorder.error
    line = f"{client.stats.summary()} -> {args.out}"
    (hint(args.server, line) if client.stats.dropped else print(line))
    return 0


def cmd_testbed_run(args: argparse.Namespace) -> int:
    from mmtrack.testbed.run import run_protocol

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    folders = run_protocol(args.protocol, args.out, dry_run=args.dry_run, seed=args.seed, progress=progress)
    print(f"{len(folders)} trials -> {args.out} (score them: mmtrack testbed score {args.out})")
    return 0


def cmd_testbed_score(args: argparse.Namespace) -> int:
    from mmtrack.testbed.trials import score_trial

    root = Path(args.trials)
    folders = sorted(p for p in root.iterdir() if (p / "trial.yaml").exists()) if root.is_dir() else []
    if not folders:
        raise MmtrackError(f"{root}: holds no trial folders (each has a trial.yaml)")
    for folder in folders:
        print(score_trial(folder).line(), flush=True)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from mmtrack.demo import run_demo

    for line in run_demo(seed=args.seed):
        print(line, flush=True)
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mmtrack.eval.experiment import PRESETS, run_experiment, stderr_progress

    repetitions, caps = PRESETS["quick" if args.quick else "paper"]
    if args.repetitions is not None:
        if args.repetitions < 1:
            raise MmtrackError(f"--repetitions must be at least 1, got {args.repetitions}")
        repetitions = dict.fromkeys(repetitions, args.repetitions)
    if args.frames is not None:
        caps = dict.fromkeys(caps, args.frames)
    start = time.perf_counter()
    run_experiment(Path(args.out), repetitions, caps, progress=stderr_progress)
    print(f"\nwrote {args.out}/tables.md, tables.csv, error_vs_distance.png, error_vs_velocity.png, boxplots.png "
          f"in {time.perf_counter() - start:.0f} s")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from mmtrack.eval.evaluate import evaluate_files

    if args.rpe_delta < 1:
        raise MmtrackError(f"--rpe-delta must be at least 1, got {args.rpe_delta}")
    offset: float | str = "auto" if args.offset == "auto" else 0.0
    if args.offset != "auto":
        try:
            offset = float(args.offset)
        except ValueError:
            raise MmtrackError(f"--offset must be 'auto' or seconds, got {args.offset!r}") from None
    for line in evaluate_files(args.estimate, args.truth, body=args.body, truth_body=args.truth_body, offset=offset,
                               align=args.align, max_gap=args.max_gap, camera_body=args.camera_body,
                               rpe_delta=args.rpe_delta):
        print(line)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from mmtrack import bench

    if args.frames < 1:
        raise MmtrackError(f"--frames must be at least 1, got {args.frames}")
    for line in bench.run_speed(args.scenario, frames=args.frames):
        print(line, flush=True)
    if args.accuracy:
        for line in bench.run_accuracy(bench.ACCURACY_SCENARIOS, frames=args.frames):
            print(line, flush=True)
    if args.crb:
        for line in bench.run_cramer_rao():
            print(line, flush=True)
    if args.detection:
        for line in bench.run_detection(cells=args.cells):
            print(line, flush=True)
    if args.refinement:
        from mmtrack.eval.suite import run_refinement_suite

        for line in run_refinement_suite(args.scenes, frames=args.scene_frames, first_seed=args.first_seed):
            print(line, flush=True)
    if args.live:
        for line in bench.run_live(args.live_seconds):
            print(line, flush=True)
    if args.soak is not None:
        if not math.isfinite(args.soak) or args.soak <= 0:
            raise MmtrackError(f"--soak must be a positive number of minutes, got {args.soak}")
        for line in bench.run_soak(args.soak, interval_minutes=min(10.0, args.soak / 2)):
            print(line, flush=True)
    if args.generalization:
        from mmtrack.eval.suite import run_suite

        if args.scenes < 1:
            raise MmtrackError(f"--scenes must be at least 1, got {args.scenes}")
        for line in run_suite(args.scenes, frames=args.scene_frames, first_seed=args.first_seed):
            print(line, flush=True)
        for line in bench.run_generalization_speed(args.scenes, frames=args.scene_frames, first_seed=args.first_seed):
            print(line, flush=True)
    return 0


def _board_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--board", required=True, metavar="COLSxROWS",
                        help="chessboard: inner corners (e.g. 9x6); with --charuco: squares (e.g. 7x5)")
    parser.add_argument("--square", required=True, type=float, help="square side, metres")
    parser.add_argument("--charuco", action="store_true", help="a ChArUco board instead of a chessboard")
    parser.add_argument("--dictionary", default="4X4_50", help="ChArUco ArUco dictionary (default 4X4_50)")
    parser.add_argument("--marker", type=float, help="ChArUco marker side, metres")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mmtrack", description="Mobile motion capture with a near-infrared stereo pair.")
    parser.add_argument("--version", action=_VersionAction, nargs=0, help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("track", help="track rigid bodies in a recorded stereo sequence")
    _stereo_input_args(p)
    p.add_argument("--bodies", required=True, help="bodies.yaml")
    p.add_argument("--out", help="poses: FILE.csv (default), FILE.tum, FILE.bag (a ROS 2 bag), or - (CSV on "
                                  "standard output)")
    p.add_argument("--publish", action="append", choices=["ros2", "foxglove"],
                   help="also send the poses live: ros2 (DDS, no ROS install needed) or foxglove (a WebSocket); "
                        "may be given twice")
    p.add_argument("--view", nargs="?", const="", metavar="FILE.rrd",
                   help="also log every stage and pose to rerun: its viewer on a display, else (or given a "
                        "name) an .rrd file (default mmtrack.rrd)")
    p.add_argument("--format", choices=["csv", "tum", "rosbag"], help="output format (default: by the ending of --out)")
    p.add_argument("--estimate", choices=["filtered", "smoothed"],
                   help="the latest (filtered) or lag-delayed smoothed estimate (default: from the config)")
    p.set_defaults(run=cmd_track)

    p = sub.add_parser("view", help="track and show every stage and pose in rerun (on a recording or live)")
    _stereo_input_args(p)
    p.add_argument("--bodies", required=True, help="bodies.yaml")
    p.add_argument("--save", metavar="FILE.rrd", help="save the log to this file instead of opening the viewer "
                                                       "(the default without a display: mmtrack.rrd)")
    p.set_defaults(run=cmd_view)

    p = sub.add_parser("markers", help="triangulate individual retroreflectors, no bodies needed")
    _stereo_input_args(p)
    p.add_argument("--out", required=True, help="MARKERS.csv")
    p.set_defaults(run=cmd_markers)

    bodies = sub.add_parser("bodies", help="define a body from a recording, refine its markers, check a body file")
    body_commands = bodies.add_subparsers(dest="bodies_command", metavar="ACTION", parser_class=_Parser,
                                          required=True)
    p = body_commands.add_parser("define", help="a new body from a recording of it, held still or moved slowly")
    _stereo_input_args(p)
    p.add_argument("--name", required=True, help="the new body's name")
    p.add_argument("--id", required=True, type=int, help="the new body's integer id")
    p.add_argument("--out", required=True, help="bodies.yaml to write")
    p.add_argument("--append", action="store_true", help="add the body to --out's bodies (it must be told apart)")
    p.add_argument("--frame", metavar="A,B,C", help="body frame from markers A, B, C (numbers as printed): origin "
                                                     "at A, x towards B, C in the xy-plane (default: centroid and "
                                                     "principal axes)")
    p.add_argument("--diameter", type=float, help="marker diameter, metres (default: from the blobs' size)")
    p.add_argument("--marker-type", choices=["disc", "sphere"], default="disc", help="default disc")
    p.set_defaults(run=cmd_bodies_define)
    for action, run, text in (("refine", cmd_bodies_refine, "refine a body's markers from a recording of it moving"),
                              ("check", cmd_bodies_check, "check a body file against a recording, marker by marker")):
        p = body_commands.add_parser(action, help=text)
        _stereo_input_args(p)
        p.add_argument("--bodies", required=True, help="bodies.yaml")
        p.add_argument("--name", help="the body to " + action + " (default: every body in the file)")
        p.add_argument("--tolerance", type=float, default=0.010,
                       help="how far off the file's distances may be to find the body, metres (default 0.010)")
        if action == "refine":
            p.add_argument("--out", required=True, help="bodies.yaml to write (every body, this one refined)")
        p.set_defaults(run=run)

    testbed = sub.add_parser("testbed", help="the paper's testbed: record OptiTrack ground truth (NatNet)")
    testbed_commands = testbed.add_subparsers(dest="testbed_command", metavar="ACTION", parser_class=_Parser,
                                              required=True)
    p = testbed_commands.add_parser("mocap", help="record Motive's rigid bodies over NatNet until Ctrl-C "
                                                  "(or --seconds) into a CSV that mmtrack eval --truth reads")
    p.add_argument("--server", default="127.0.0.1", help="the Motive machine's address (default 127.0.0.1)")
    p.add_argument("--command-port", type=int, default=1510, help="Motive's command port (default 1510)")
    p.add_argument("--multicast", metavar="GROUP", help="receive Motive's multicast stream on this group "
                                                        "(Motive's default is 239.255.42.99); default: unicast")
    p.add_argument("--data-port", type=int, default=1511, help="multicast data port (default 1511)")
    p.add_argument("--local", default="0.0.0.0", help="this machine's address on Motive's network")
    p.add_argument("--seconds", type=float, help="stop after this long (default: at Ctrl-C)")
    p.add_argument("--out", required=True, help="NATNET.csv to write")
    p.set_defaults(run=cmd_testbed_mocap)
    p = testbed_commands.add_parser("run", help="the paper's trials on the testbed, each into a folder of its own "
                                                "(stereo and RGB frames, device states, NatNet ground truth)")
    p.add_argument("protocol", help="PROTOCOL.yaml (hardware/testbed/protocol.yaml is the paper's)")
    p.add_argument("--out", required=True, help="a new folder for the trials")
    p.add_argument("--dry-run", action="store_true", help="against the simulated servo, rail, Motive and cameras")
    p.add_argument("--seed", type=int, default=0, help="the dry run's noise (default 0)")
    p.set_defaults(run=cmd_testbed_run)
    p = testbed_commands.add_parser("score", help="track every trial folder and score it against its NatNet truth")
    p.add_argument("trials", help="the folder mmtrack testbed run wrote")
    p.set_defaults(run=cmd_testbed_score)

    p = sub.add_parser("calibrate", help="stereo calibration from chessboard or ChArUco image pairs")
    p.add_argument("--left", required=True, help="left images: folder or quoted glob")
    p.add_argument("--right", required=True, help="right images: folder or quoted glob")
    _board_args(p)
    p.add_argument("--out", required=True, help="rig.yaml to write")
    p.set_defaults(run=cmd_calibrate)

    p = sub.add_parser("board", help="write a printable calibration board as a PNG")
    _board_args(p)
    p.add_argument("--dpi", type=float, default=300.0, help="printer resolution (default 300)")
    p.add_argument("--margin", type=float, default=0.01, help="white margin, metres (default 0.01)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.set_defaults(run=cmd_board)

    p = sub.add_parser("sim", help="render a scenario of the paper's testbed into a recording folder")
    p.add_argument("scenario", nargs="?", help="scenario name (see --list)")
    p.add_argument("--list", action="store_true", help="print the scenarios, one per line")
    p.add_argument("--out", help="folder to write")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0); same seed, same bytes")
    p.add_argument("--frames", type=int, help="render only the first N frames")
    p.add_argument("--no-rgb", action="store_true", help="skip the RGB camera's frames")
    p.set_defaults(run=cmd_sim)

    p = sub.add_parser("demo", help="render the paper's testbed, track it, print accuracy and speed")
    p.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    p.set_defaults(run=cmd_demo)

    p = sub.add_parser("experiment", help="the paper's trials through AprilTag and mmtrack: Tables I-IV, figures")
    p.add_argument("--out", default="experiment", help="folder for tables.md, tables.csv and figures")
    p.add_argument("--quick", action="store_true", help="one repetition, trials cut to 15/75 frames (about a minute)")
    p.add_argument("--repetitions", type=int, help="repetitions of every trial (default: the paper's 30/30/5)")
    p.add_argument("--frames", type=int, help=argparse.SUPPRESS)
    p.set_defaults(run=cmd_experiment)

    p = sub.add_parser("eval", help="an estimated trajectory against ground truth: the paper's metrics")
    p.add_argument("estimate", help="poses: our CSV or a TUM file")
    p.add_argument("--truth", required=True, help="ground truth: TUM, our CSV / truth.csv, or an OptiTrack Motive CSV")
    p.add_argument("--body", help="the body to evaluate (default: every body in the estimate)")
    p.add_argument("--truth-body", help="the ground truth's body or rigid body name, when it differs")
    p.add_argument("--offset", default="0", help="truth clock minus estimate clock, seconds, or 'auto' (default 0)")
    p.add_argument("--align", choices=["none", "rigid"], default="none",
                   help="rigid: align the estimate to the truth first (their frames differ)")
    p.add_argument("--max-gap", type=float, default=0.05, help="no interpolation across truth gaps longer (s)")
    p.add_argument("--camera-body", metavar="NAME",
                   help="the mocap rigid body on the camera assembly: the truth is brought into the left camera's "
                        "frame by solving the hand-eye transforms (for takes where the cameras move)")
    p.add_argument("--rpe-delta", type=int, default=1, metavar="N",
                   help="relative pose error between poses N apart (default 1; evo's --delta N --delta_unit f)")
    p.set_defaults(run=cmd_eval)

    p = sub.add_parser("bench", help="time every stage on one core; optionally accuracy and the Cramer-Rao check")
    p.add_argument("--scenario", default="occlusion", help="scenario to time (default: occlusion, 4 markers)")
    p.add_argument("--frames", type=int, default=150, help="frames to time (default 150)")
    p.add_argument("--accuracy", action="store_true", help="also RMSE and NEES on dynamic trials")
    p.add_argument("--crb", action="store_true", help="also per-frame error / Cramer-Rao bound on every static trial")
    p.add_argument("--detection", action="store_true",
                   help="also the detection grid: scatter / Cramer-Rao bound, bias and reported sigma per blob")
    p.add_argument("--cells", type=int, default=150, help="cells of the detection grid (default 150)")
    p.add_argument("--soak", type=float, nargs="?", const=60.0, default=None, metavar="MINUTES",
                   help="also a simulated stream of MINUTES (default 60) at 30 Hz: ms a frame and memory per "
                        "interval, which must stay flat")
    p.add_argument("--refinement", action="store_true",
                   help="also tracking with body files refined from a take (markers 3 mm off) against the exact "
                        "files, on --scenes generated scenes")
    p.add_argument("--live", action="store_true",
                   help="also capture-to-publish latency: two camera threads playing at 30 fps, tracked, published")
    p.add_argument("--live-seconds", type=float, default=20.0, help="length of the --live run (default 20 s)")
    p.add_argument("--generalization", action="store_true",
                   help="also the generalization suite: generated rigs, bodies, ranges and motion, scored")
    p.add_argument("--scenes", type=int, default=200, help="scenes of the generalization suite (default 200)")
    p.add_argument("--scene-frames", type=int, default=30, help="frames per generated scene (default 30)")
    p.add_argument("--first-seed", type=int, default=0, help="seed of the first generated scene (default 0)")
    p.set_defaults(run=cmd_bench)
    return parser


def _show_hints() -> None:
    """The package's hints as one stderr line each (once per process)."""
    import logging

    from mmtrack.errors import log

    class CurrentStderr(logging.StreamHandler):
        """Writes to whatever sys.stderr is when a hint is emitted (callers and tests redirect it)."""

        @property
        def stream(self):  # noqa: ANN202 - logging's own attribute
            return sys.stderr

        @stream.setter
        def stream(self, _value) -> None:
            pass

    if not any(type(h).__name__ == "CurrentStderr" for h in log.handlers):
        handler = CurrentStderr()
        handler.setFormatter(logging.Formatter("mmtrack: warning: %(message)s"))
        log.addHandler(handler)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "command", None) is None:
        parser.print_help()
        return EXIT_USAGE
    _show_hints()
    try:
        return int(args.run(args) or 0)
    except MmtrackError as exc:
        sys.stderr.write(f"mmtrack {args.command}: error: {exc}\n")
        return EXIT_USAGE
    except BaseException as exc:  # a Ctrl-C, or the ImportError one caused
        from mmtrack.__main__ import is_interrupt

        if not is_interrupt(exc):
            raise
        sys.stderr.write("interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())



