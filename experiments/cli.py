"""`fem-jax`: one command for the package's jobs; each subcommand is an experiments module.

    fem-jax identify            the main job: staged and joint identification (experiments.joint_identification)
    fem-jax diagnose            sim-to-real gap diagnosis of a dataset (experiments.diagnose)
    fem-jax validate-diagnosis  the diagnosis, blind, on the bundled recordings (experiments.validate_diagnosis)
    fem-jax record              record a session from the board and the camera (experiments.record)
    fem-jax live                the live estimate loop (experiments.live)
    fem-jax emulate             the board's firmware on a pseudo-terminal (experiments.lab.board)
    fem-jax make-datasets       the synthetic lab's recordings (experiments.make_datasets)
    fem-jax solve-devices       devices under their nominal loads (experiments.solve_devices)
    fem-jax ship-reduced        write a device's reduced chain into meshes/reduced/ (experiments.ship_reduced)
    fem-jax bench fem|estimate|live   the benchmarks (bench live --soak MINUTES: the soak run)

`fem-jax SUBCOMMAND --help` shows a subcommand's options. The modules run as well with
`python -m experiments.<module>`.
"""
from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "identify": "experiments.joint_identification",
    "diagnose": "experiments.diagnose",
    "validate-diagnosis": "experiments.validate_diagnosis",
    "record": "experiments.record",
    "live": "experiments.live",
    "emulate": "experiments.lab.board",
    "make-datasets": "experiments.make_datasets",
    "solve-devices": "experiments.solve_devices",
    "seed-spread": "experiments.seed_spread",
    "ship-reduced": "experiments.ship_reduced",
}
BENCHES = {"fem": "experiments.bench_fem", "estimate": "experiments.bench_estimate", "live": "experiments.bench_live"}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    command, rest = argv[0], argv[1:]
    if command == "bench":
        if not rest or rest[0] not in BENCHES:
            print(f"fem-jax bench: expected one of {', '.join(BENCHES)}", file=sys.stderr)
            return 2
        module, rest = BENCHES[rest[0]], rest[1:]
    elif command in COMMANDS:
        module = COMMANDS[command]
    else:
        print(f"fem-jax: unknown command {command!r} (commands: {', '.join([*COMMANDS, 'bench'])})", file=sys.stderr)
        return 2
    sys.argv = [f"fem-jax {command}", *rest]  # argparse's program name in --help
    return importlib.import_module(module).main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
