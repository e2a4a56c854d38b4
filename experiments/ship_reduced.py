"""Ship a device's reduced calibration chain with the repository (meshes/reduced/).

    python -m experiments.ship_reduced [--devices finger_bellows]

Trains (or finds) the reduced chain that calibration and the diagnosis run on
(`calibration.chain.reduced_chain`, at the device file's material: it does not depend on the
data) and keeps each problem in meshes/reduced/ under the fingerprint of its mesh, material law,
inverse problem and training options (`fem_jax.reduced.fingerprint`). Runs then read it from
there instead of training it (the bellows finger's chain takes ~6 min to train on 2 cores). A
shipped file whose device, law or training has changed since is not found under the new
fingerprint and is retrained by the run, never used; this script then removes the device's
files that no current problem names, so that only the current chain ships.
"""
from __future__ import annotations

import argparse

SHIPPED = ("finger_bellows",)  # the devices whose chain_engine is "reduced" on their default mesh


def shipped_files(device: str, est=None) -> dict:
    """{file name in meshes/reduced/: fingerprint} of the device's current chain problems (est:
    its calibration.chain.Estimator, if already built)."""
    from calibration import chain as ch
    from fem_jax import reduced as rd

    est = est or ch.make_estimator(device)
    params, spec, opts, points = ch.chain_problems(est, ch.model_params(est.device.material.E))
    fps = [rd.fingerprint(model, spec, params, opts) for model, _ in points.values()]
    return {rd.reduced_file(stem, fp): fp for (_, stem), fp in zip(points.values(), fps)}


def ship(device: str, est=None) -> list:
    """Train the device's chain into meshes/reduced/ (what is there already under the current
    fingerprint is kept) and remove its stale files there; the names of the files kept."""
    from calibration import chain as ch
    from fem_jax import reduced as rd

    est = est or ch.make_estimator(device)
    d = rd.SHIPPED_REDUCED_DIR
    d.mkdir(parents=True, exist_ok=True)
    # the cache is the shipped folder itself: looked in once
    ch.reduced_chain(est, ch.model_params(est.device.material.E), progress=True, cache=d, use_shipped=False)
    keep = shipped_files(device, est)
    stems = {name.rsplit("_", 1)[0] for name in keep}
    for f in d.glob("*.npz"):
        if f.stem.rsplit("_", 1)[0] in stems and f.name not in keep:
            print(f"removing stale {f.name}")
            f.unlink()
    return sorted(keep)


def main(argv=None):
    import jax

    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", nargs="+", default=list(SHIPPED))
    args = ap.parse_args(argv)
    for device in args.devices:
        for name in ship(device):
            print(f"{device}: meshes/reduced/{name}")


if __name__ == "__main__":
    main()
