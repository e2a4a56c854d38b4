"""The reduced model trained as a device file says is within the estimator's error budget over
the whole box (issue 15: markers <= 0.1 % of the length, force <= 0.5 % of 5 N), measured at
actuation values off its training samples."""
import numpy as np

from fem_jax import devices as dv
from fem_jax import reduced as rd


def test_device_trained_reduced_model_is_within_budget_over_the_box(small_finger, small_finger_dev):
    model, dev = small_finger, small_finger_dev
    p = dv.device_params(model, dev)
    spec = dv.device_spec(model, dev, p, pads="x20mm", qp="jax")
    rm = rd.build_reduced(model, spec, p, **dv.reduced_training(dev), progress=False)
    box = rd.error_over_box(rm, spec, p, n=8)
    assert box["failed"] == [] and len(box["per_sample"]["markers_pct_of_length"]) == 8
    # the samples span the box, not a corner of it
    lam = rd.sample_actuation(spec, 8, seed=box["seed"])
    assert np.all(np.ptp(lam, axis=0) > 0.5 * (np.array(spec.upper) - np.array(spec.lower)))
    assert box["markers_max_pct_of_length"] <= 0.1
    assert box["unknown_max_abs"]["x20mm"] <= 0.005 * 5.0
