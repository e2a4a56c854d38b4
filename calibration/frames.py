"""Recordings -> synchronised frames in the model frame, and the nominal shape vector.

Frames are taken at the camera's instants (30 Hz), as the paper does ("downsampled to 30 Hz to
synchronize with the vision measurements"): the sensor board's resistances, the pressure and
the force-torque reading are linearly interpolated to each camera timestamp; camera frames
outside a stream's span (more than EDGE_S beyond its ends: streams start and stop at different
instants, and a lagging camera's last frames come after the board's last sample) are dropped,
with a warning, and a recording whose streams share under MIN_OVERLAP of the camera's span is
refused (a broken clock, not a late start). Marker pixels go
to metres in the bending plane through the rig's camera calibration (calibration.tracker), and
the base reference marker is taken as coincident with the model's base point (the paper's
convention), which fixes the camera-to-model translation.

The nominal shape vector is what the estimator's effectors read, as the device file's readout
says (fem_jax.devices); the first markers sit over the sensor points, one each, at the same x:
- "angles": the tangent angle [rad] of the sensor line at the sensor points, from the marker
  polyline (the strip: markers on the narrow side at mid-thickness share the sensor line's
  angle in planar bending);
- "positions": the (x, z) positions [m] of the sensor points, from the markers over them moved
  by the sensor's height offset (its z minus the markers' z) along the local normal of the
  marker polyline (the finger: markers at mid-base height, the sensor on the bottom face).
Tangents come from the three-point (non-uniform) parabola through each marker and its
neighbours; the base point is the first polyline vertex.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fem_jax import devices as dv

from .dataset import DatasetError, Recording
from .tracker import CameraCalibration, pixels_to_plane


class Frames(NamedTuple):
    """Synchronised frames of one recording (n frames at the camera's timestamps).

    t (n,) [s]; resistance (n, n_seg) [ohm]; markers (n, n_markers, 2) model-frame (x, z) [m];
    pressure (n,) [Pa] (zeros for the strip); force (n,) [N] measured normal force (NaN where
    not recorded); pad (n,) index into `pads` of the arm's nominal contact point nearest in time
    (-1: no arm in this recording); pads: the contacts' nominal x [m] in order of appearance."""

    t: np.ndarray
    resistance: np.ndarray
    markers: np.ndarray
    pressure: np.ndarray
    force: np.ndarray
    pad: np.ndarray
    pads: tuple


def base_point(device: dv.Device) -> np.ndarray:
    """The model's base reference point (x, z) [m]: the marker line (the first marker's height)
    at the clamp (x = 0)."""
    return np.array([0.0, device.point_sets["markers"][0, 2]])


EDGE_S = 0.1  # [s] a stream is held at its end value at most this far beyond it
MIN_OVERLAP = 0.9  # of the camera's time span, that every stream must cover


def _interp(t, ts, values):
    values = np.asarray(values, float)
    if values.ndim == 1:
        return np.interp(t, ts, values)
    return np.stack([np.interp(t, ts, values[:, j]) for j in range(values.shape[1])], 1)


def aligned_frames(rec: Recording, camera: dict, device: dv.Device) -> Frames:
    """Frames of a loaded recording of `device` given its dataset's camera calibration dict."""
    calib = CameraCalibration.from_dict(camera)
    cam = rec.streams["camera"]
    t = cam["t"]
    xz = pixels_to_plane(calib, cam["markers_px"])                      # (n, m, 2)
    base = np.median(pixels_to_plane(calib, cam["base_px"]), axis=0)   # the base does not move
    markers = xz - base + base_point(device)
    others = [k for k in ("sensor", "pressure", "force") if k in rec.streams]
    keep = np.ones(len(t), bool)
    for k in others:
        ts = rec.streams[k]["t"]
        inside = (t >= ts[0] - EDGE_S) & (t <= ts[-1] + EDGE_S)
        if inside.sum() < 2 or t[inside][-1] - t[inside][0] < MIN_OVERLAP * (t[-1] - t[0]):
            raise DatasetError(f"{rec.path}/{k}: stream covers [{ts[0]:.3f}, {ts[-1]:.3f}] s but the camera "
                               f"needs [{t[0]:.3f}, {t[-1]:.3f}] s (less than {MIN_OVERLAP:.0%} of it in common)")
        keep &= inside
    if not keep.all():
        warnings.warn(f"{rec.path}: {int((~keep).sum())} of {len(t)} camera frames lie outside the "
                      f"{'/'.join(others)} streams' span and are left out", stacklevel=2)
        t, markers = t[keep], markers[keep]
    R = _interp(t, rec.streams["sensor"]["t"], rec.resistance_ohm)
    pressure = (_interp(t, rec.streams["pressure"]["t"], rec.streams["pressure"]["pressure_pa"])
                if "pressure" in rec.streams else np.zeros_like(t))
    force = (_interp(t, rec.streams["force"]["t"], rec.streams["force"]["force_n"])
             if "force" in rec.streams else np.full_like(t, np.nan))
    contacts = rec.meta.get("contacts") or []
    pads = tuple(sorted({float(c["pad_x_m"]) for c in contacts}))
    pad = -np.ones(len(t), int)
    if contacts:
        # the nearest contact window in time (inside a window: distance 0)
        dist = np.stack([np.maximum(np.maximum(c["t_start"] - t, t - c["t_end"]), 0.0) for c in contacts], 1)
        which = np.argmin(dist, axis=1)
        pad = np.array([pads.index(float(contacts[k]["pad_x_m"])) for k in which])
    return Frames(t, R, markers, pressure, force, pad, pads)


def _tangents(P, xp):
    """Unit tangents (..., k, 2) at the interior vertices 1..k of polylines P (..., k + 2, 2)
    (the last vertex needs a neighbour beyond it), by the non-uniform three-point parabola;
    xp the array module (numpy or jax.numpy)."""
    a, b, c = P[..., :-2, :], P[..., 1:-1, :], P[..., 2:, :]
    h1 = xp.linalg.norm(b - a, axis=-1, keepdims=True)
    h2 = xp.linalg.norm(c - b, axis=-1, keepdims=True)
    d = (h1 ** 2 * (c - b) + h2 ** 2 * (b - a)) / (h1 * h2 * (h1 + h2))
    return d / xp.linalg.norm(d, axis=-1, keepdims=True)


def nominal_shape_vector(device: dv.Device, markers):
    """The estimator's target vector from marker positions (n, n_markers, 2) [m] (see module
    docstring): "angles" (n, n_sensor) [rad]; "positions" (n, 2 n_sensor) flattened (x, z) [m]
    (the strip: 8 angles; the finger: 16 positions). A JAX array in gives a JAX array out,
    traceable (the diagnosis differentiates it with respect to marker offsets); anything else
    is computed in numpy float64."""
    xp = jnp if isinstance(markers, jax.Array) else np
    markers = markers if xp is jnp else np.asarray(markers, float)
    sensor_pts = device.point_sets[device.readout["set"]]
    n_sensor = len(sensor_pts)
    if markers.shape[1] < n_sensor + 1:
        raise ValueError(f"need at least {n_sensor + 1} markers for the shape vector, got {markers.shape[1]}")
    base = xp.broadcast_to(xp.asarray(base_point(device)), markers[:, :1].shape)
    poly = xp.concatenate([base, markers], axis=1)  # base, m0 .. m_last
    tan = _tangents(poly[:, : n_sensor + 2], xp)  # at m0 .. m_{n_sensor - 1}
    if device.readout["kind"] == "angles":
        return xp.arctan2(tan[..., 1], tan[..., 0])
    normal = xp.stack([-tan[..., 1], tan[..., 0]], -1)
    offset = float(sensor_pts[0, 2] - device.point_sets["markers"][0, 2])  # [m] sensor below the markers: < 0
    sensor = markers[:, :n_sensor] + offset * normal
    return sensor.reshape(markers.shape[0], -1)
