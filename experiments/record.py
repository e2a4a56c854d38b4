"""Record a session on the bench: the sensor board (and its pressure sentences) and the camera, into a dataset.

    python -m experiments.record --port /dev/ttyACM0 --device finger --session train --board board.json \\
        --camera 0 --camera-calibration camera.json --out recordings/finger_day1 [--duration 600]
    python -m experiments.record --recover recordings/finger_day1.journal --out recordings/finger_day1

While it runs, every sample goes into a journal beside the output (`<out>.journal`, chunks
flushed every second: a crash loses at most the last second); when it ends (--duration, or
Ctrl-C) the journal becomes the dataset `out` (atomically, never over an existing one) and is
removed. After a crash, `--recover JOURNAL --out DATASET` makes the dataset from what the journal
holds (the journal is kept). A recording is split where a stream has a gap (a stall, an
unplug): sessions `train`, `train.2`, ... (datasets/README.md). `--board` is a JSON file of the
board's settings (vcc_v, r_ref_ohm, adc_bits, rate_hz, divider) or a recording directory whose
meta.json has them; `--camera` a device index, a video file or an image-sequence pattern;
`--camera-calibration` a camera.json (the format of a dataset's).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def board_settings(path) -> dict:
    """The board's settings from a JSON file or a recording directory's meta.json ("board")."""
    path = Path(path)
    file = path / "meta.json" if path.is_dir() else path
    try:
        d = json.loads(file.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"--board {path}: unreadable ({e})")
    board = d.get("board", d)
    missing = [k for k in ("vcc_v", "r_ref_ohm", "adc_bits", "rate_hz", "divider") if k not in board]
    if missing:
        raise SystemExit(f"--board {file}: missing {', '.join(missing)}")
    return board


def camera_calibration(path):
    from calibration.tracker import CameraCalibration

    try:
        d = json.loads(Path(path).read_text())
        return d, CameraCalibration.from_dict(d)
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"--camera-calibration {path}: not a camera calibration ({type(e).__name__}: {e})")


def add_source_args(ap: argparse.ArgumentParser, required: bool = True) -> None:
    """The bench's inputs, shared by record and live."""
    ap.add_argument("--port", required=required, help="the board: a device path (e.g. /dev/ttyACM0) or a pyserial URL")
    ap.add_argument("--device", required=required, help="device id (strip, finger) or a device file (.toml)")
    ap.add_argument("--board", required=required, type=Path, help="board settings: JSON file or a recording directory")
    ap.add_argument("--n-seg", type=int, default=8, help="sensor segments per board line")
    ap.add_argument("--camera", default=None, help="camera: device index, video file or image pattern (frame_%%02d.png)")
    ap.add_argument("--camera-calibration", type=Path, default=None, help="camera.json of the camera")
    ap.add_argument("--camera-rate", type=float, default=30.0, help="camera frame rate [Hz] (a file is paced to it)")
    ap.add_argument("--pressure-rate", type=float, default=100.0, help="the board's pressure sentences [Hz]")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")


def journal_path_for(out: Path) -> Path:
    """The journal beside an output path: `<out>.journal`."""
    return out.with_name(out.name + ".journal")


def open_bench(a, journal_path: Path | None, session: str, protocol: str):
    """(reader, device, journal or None, camera tuple or None) from the parsed arguments."""
    from calibration.board import BoardReader
    from calibration.journal import Journal
    from fem_jax import devices as dv

    dev = dv.load(a.device)
    board = board_settings(a.board)
    camera, cam_dict = None, None
    if a.camera is not None:
        if a.camera_calibration is None:
            raise SystemExit("--camera needs --camera-calibration (camera.json)")
        cam_dict, calib = camera_calibration(a.camera_calibration)
        camera = (a.camera, calib, len(dev.point_sets["markers"]), a.camera_rate)
    rates = {"sensor": board["rate_hz"]} | ({"camera": a.camera_rate} if camera else {}) \
        | ({"pressure": a.pressure_rate} if dev.has_pressure else {})
    journal = None if journal_path is None else Journal(journal_path, dev.id, session, protocol, board, cam_dict,
                                                        rates, description=f"recorded on the bench from {a.port}")
    return BoardReader(a.port, n_seg=a.n_seg), dev, journal, camera


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="the new dataset directory")
    ap.add_argument("--recover", type=Path, default=None, help="a journal a crashed recording left: make it --out")
    ap.add_argument("--session", default="train", help="the session's name (train, val, test, sweep, ...)")
    ap.add_argument("--protocol", default="hand", choices=("hand", "sweep"))
    add_source_args(ap, required=False)
    a = ap.parse_args(argv)
    from calibration import journal as jn
    from calibration.live import run_bench

    if a.recover is not None:
        paths, report = jn.recover(a.recover, a.out)
        print(json.dumps({"recordings": [str(p) for p in paths], **report, "journal_kept": str(a.recover)}))
        return 0
    for need in ("port", "device", "board", "camera", "camera_calibration"):
        if getattr(a, need) is None:
            ap.error(f"--{need.replace('_', '-')} is required to record (a dataset has a camera stream)")
    if a.out.exists():
        ap.error(f"--out {a.out}: exists; a recording is never overwritten")
    journal_path = journal_path_for(a.out)
    reader, dev, journal, camera = open_bench(a, journal_path, a.session, a.protocol)
    print(f"recording {dev.id} from {a.port} into {journal_path} (Ctrl-C to stop)", file=sys.stderr)
    summary = run_bench(reader, journal=journal, camera=camera, duration_s=a.duration)
    paths, report = journal.finish(a.out)
    print(json.dumps({"recordings": [str(p) for p in paths], **report, "board": summary["board"],
                      "camera": summary["camera"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
