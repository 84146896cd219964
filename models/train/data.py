"""Loading and validation of `taco-sim datagen` datasets (format "taco-dataset/1").

A dataset folder holds `manifest.json` and one `.npy` file per field. `load_dataset` checks the
manifest's format, feature layout, file dtypes and shapes (and optionally each file's sha256)
before building model inputs, and fails with a `DatasetError` naming the problem otherwise.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass

import numpy as np

DATASET_FORMAT = "taco-dataset/1"

# taco_core::GAIN_NAMES (the Rust crate is the definition: taco-model refuses a model whose
# input_layout differs, and datasets record these names in their manifest).
GAIN_NAMES = ["kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k_r", "k_omega"]
# How datasets written before the names were unified (issue #12) spell the gains.
LEGACY_GAIN_NAMES = ["kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "kR", "kOmega"]
OBS_NAMES = [
    "vx_world_m_s", "vy_world_m_s", "vz_world_m_s",
    "qx", "qy", "qz", "qw",
    "wx_body_rad_s", "wy_body_rad_s", "wz_body_rad_s",
]
POS_ERR_NAMES = ["ex_world_m", "ey_world_m", "ez_world_m"]
MEASURE_NAMES = [
    "mean_abs_pos_err_x_m", "mean_abs_pos_err_y_m", "mean_abs_pos_err_z_m",
    "mean_vel_err_m_s", "mean_body_rate_rad_s", "mean_thrust_n", "mean_moment_nm",
    "terminal_pos_err_m",
]
MEASURE_UNITS = ["m", "m", "m", "m/s", "rad/s", "N", "N*m", "m"]
LOOKAHEAD_POINTS = 21
HORIZON_STEPS = 100  # the predictor's horizon H, control steps of 0.01 s (taco_core::layout)
TAU_NAMES = [f"tau{k}_{a}" for k in range(LOOKAHEAD_POINTS) for a in "xyz"]  # k-major

# taco_core::AIRFRAME_NAMES: an X quadrotor's parameters (issue #16), the unit is the suffix.
AIRFRAME_NAMES = [
    "mass_kg", "ixx_kg_m2", "iyy_kg_m2", "izz_kg_m2", "arm_length_m", "k_eta_n_s2",
    "k_m_n_m_s2", "k_d_kg", "k_z_kg", "k_h_kg_m", "c_dx_n_s2_m2", "c_dy_n_s2_m2",
    "c_dz_n_s2_m2", "tau_m_s", "rotor_speed_max_rad_s",
]
#: Airframe inputs the model takes the log of (the others may be 0: lift and parasitic drag).
AIRFRAME_LOG_INPUTS = [n not in ("k_h_kg_m", "c_dx_n_s2_m2", "c_dy_n_s2_m2", "c_dz_n_s2_m2")
                       for n in AIRFRAME_NAMES]

#: Input layout of each model variant: gains, observation, then the reference information
#: (and, for the multi-airframe model, the airframe).
INPUT_LAYOUTS = {
    "full": GAIN_NAMES + OBS_NAMES + TAU_NAMES,  # 8 + 10 + 63 = 81
    "notraj": GAIN_NAMES + OBS_NAMES + POS_ERR_NAMES,  # 8 + 10 + 3 = 21
    "full_airframe": GAIN_NAMES + OBS_NAMES + TAU_NAMES + AIRFRAME_NAMES,  # 81 + 15 = 96
}


def mirror_columns(d_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """0/1 masks over the inputs of `full` and `full_airframe` (their first 81 columns are
    the same; the airframe after them never changes): (a) the columns that change sign under
    the mirror x → −x, (b) those that change sign under y → −y (a column in both changes under
    either), and the τ̄ x and y columns. v and τ̄ are vectors; q = (x, y, z, w) is a rotation
    (M R M: x gets the sign of y's mirror, y of x's, z of both) and ω a pseudo-vector (the
    same). Gains and measures do not change (model.TacoMLP.make_canonical)."""
    a, b = np.zeros(d_in), np.zeros(d_in)
    a[[8, 12, 13, 16, 17]] = 1.0      # vx; qy, qz; ωy, ωz
    b[[9, 11, 13, 15, 17]] = 1.0      # vy; qx, qz; ωx, ωz
    tau_x, tau_y = np.zeros(d_in), np.zeros(d_in)
    tau_x[18:81:3] = 1.0
    tau_y[19:81:3] = 1.0
    return a + tau_x, b + tau_y, tau_x, tau_y


def mirrored(x: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """The mirror image (x → sx·x, y → sy·y, sx, sy = ±1) of `full` / `full_airframe` inputs."""
    a, b, _, _ = mirror_columns(x.shape[1])
    return (x * ((1 + a * (sx - 1)) * (1 + b * (sy - 1)))).astype(x.dtype)


#: The four mirror images (sx, sy) of the X quadrotor's symmetry group.
MIRRORS = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))


def variant_of(meta: dict) -> str | None:
    """The INPUT_LAYOUTS key whose layout a model's metadata lists as its `input_layout`, or
    None. A guard (`full_guard`, `full_airframe_guard`) or an ensemble member has its
    predictor's layout under its own `name`, so the layout, not the name, says which it is."""
    layout = list(meta.get("input_layout", []))
    return next((v for v, names in INPUT_LAYOUTS.items() if names == layout), None)


def input_log_mask(variant: str) -> list[bool] | None:
    """Which inputs of `variant` the model takes the log of (None: none)."""
    if variant != "full_airframe":
        return None
    return [False] * len(INPUT_LAYOUTS["full"]) + AIRFRAME_LOG_INPUTS


def vehicle_airframe(vehicle: dict, where: str) -> np.ndarray:
    """The airframe parameters (AIRFRAME_NAMES order) of a manifest's `config.vehicle`
    (taco_sim::params::VehicleParams), for a single-airframe dataset; it must be of the X family
    (taco_sim::params::VehicleParams::airframe)."""
    pos = np.asarray(vehicle["rotor_pos_body_m"], dtype=np.float64)
    arm = float(np.hypot(pos[0, 0], pos[0, 1]))
    d = arm / np.sqrt(2.0)
    x_layout = np.array([[d, d, 0], [d, -d, 0], [-d, -d, 0], [-d, d, 0]])
    if (np.abs(pos - x_layout).max() > 1e-12 * arm or list(vehicle["rotor_dir"]) != [1, -1, 1, -1]
            or vehicle.get("k_flap", 0) != 0 or vehicle.get("rotor_speed_min_rad_s", 0) != 0
            or not vehicle.get("aero", True)):
        raise DatasetError(f"{where}: config.vehicle is not of the X airframe family")
    inertia = vehicle["inertia_body_kg_m2"]
    cd = vehicle["c_d_body"]
    return np.array([vehicle["mass_kg"], *inertia, arm, vehicle["k_eta"], vehicle["k_m"],
                     vehicle["k_d"], vehicle["k_z"], vehicle["k_h"], *cd, vehicle["tau_m_s"],
                     vehicle["rotor_speed_max_rad_s"]], dtype=np.float64)

#: Expected (dtype, trailing shape) of every file; the leading dimension is the sample count.
FILE_SPECS = {
    "gains.npy": ("<f4", (8,)),
    "obs.npy": ("<f4", (10,)),
    "lookahead.npy": ("<f4", (LOOKAHEAD_POINTS, 3)),
    "pos_err.npy": ("<f4", (3,)),
    "measures.npy": ("<f4", (8,)),
    "crashed.npy": ("|u1", ()),
    "traj_kind.npy": ("|u1", ()),
}
#: Written by datasets that sample airframes (`taco-sim datagen --airframes`).
AIRFRAME_FILE = ("airframe.npy", "<f4", (len(AIRFRAME_NAMES),))

CRASH_TARGET_RULE = (
    "Targets of crashed samples (crashed.npy == 1) are replaced, for every measure, by the "
    "maximum of that measure over the non-crashed samples of the training set (the values are "
    "listed in training.crash_penalty); the raw measures of a crashed sample are means over the "
    "steps before the crash and would otherwise look deceptively good."
)


class DatasetError(ValueError):
    """A dataset folder that does not match the expected format."""


@dataclass
class Dataset:
    """One dataset folder, with the model input of one variant built."""

    path: str
    manifest: dict
    x: np.ndarray  # [N, D] float32, layout INPUT_LAYOUTS[variant]
    measures: np.ndarray  # [N, 8] float32, raw measures as generated
    crashed: np.ndarray  # [N] bool
    traj_kind: np.ndarray  # [N] uint8

    @property
    def samples(self) -> int:
        return self.x.shape[0]

    @property
    def gains_per_state(self) -> int:
        return int(self.manifest["config"].get("gains_per_state", 1))


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(path: str, horizon_steps: int = HORIZON_STEPS) -> dict:
    """Reads and validates `path/manifest.json` (format, feature layout, and the horizon:
    `horizon_steps` control steps, the predictor's 100 unless a guard is trained on longer)."""
    mpath = os.path.join(path, "manifest.json")
    if not os.path.isfile(mpath):
        raise DatasetError(f"{path}: no manifest.json (not a taco-sim datagen folder?)")
    with open(mpath) as f:
        manifest = json.load(f)
    if manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(
            f"{mpath}: format {manifest.get('format')!r}, expected {DATASET_FORMAT!r}")
    layout = manifest.get("feature_layout", {})
    for key, expected in [("gains", GAIN_NAMES), ("obs", OBS_NAMES),
                          ("pos_err", POS_ERR_NAMES), ("measures", MEASURE_NAMES)]:
        if layout.get(key) != expected and not (key == "gains" and layout.get(key) == LEGACY_GAIN_NAMES):
            raise DatasetError(
                f"{mpath}: feature_layout.{key} is {layout.get(key)!r}, expected {expected!r}")
    if not str(layout.get("lookahead", "")).startswith(f"[{LOOKAHEAD_POINTS}, 3]"):
        raise DatasetError(f"{mpath}: feature_layout.lookahead is {layout.get('lookahead')!r}, "
                           f"expected a [{LOOKAHEAD_POINTS}, 3] lookahead")
    if "xyzw" not in str(layout.get("quaternion_order", "")).replace(", ", ""):
        raise DatasetError(f"{mpath}: quaternion_order {layout.get('quaternion_order')!r}, "
                           "expected x, y, z, w")
    config = manifest.get("config", {})
    for key, expected in [("horizon_steps", horizon_steps), ("dt_s", 0.01),
                          ("lookahead_dt_s", 0.05)]:
        if config.get(key) != expected:
            raise DatasetError(f"{mpath}: config.{key} is {config.get(key)!r}, expected {expected}")
    bounds = config.get("gain_bounds")
    if not (isinstance(bounds, list) and len(bounds) == 8 and all(len(b) == 2 for b in bounds)):
        raise DatasetError(f"{mpath}: config.gain_bounds must be 8 [lo, hi] pairs")
    return manifest


def load_dataset(path: str, variant: str, verify_sha256: bool = True,
                 limit: int | None = None, horizon_steps: int = HORIZON_STEPS) -> Dataset:
    """Loads a dataset folder and builds the input matrix of `variant` ("full" or "notraj").

    `limit` keeps only the first `limit` samples (nested subsets for learning curves; samples
    of one trajectory are consecutive, so a prefix is a set of whole trajectories).
    """
    if variant not in INPUT_LAYOUTS:
        raise ValueError(f"unknown model variant {variant!r}; expected one of {list(INPUT_LAYOUTS)}")
    manifest = read_manifest(path, horizon_steps)
    n = manifest.get("samples")
    files = manifest.get("files", {})
    arrays = {}
    specs = dict(FILE_SPECS)
    if variant == "full_airframe" and AIRFRAME_FILE[0] in files:
        specs[AIRFRAME_FILE[0]] = AIRFRAME_FILE[1:]
    for name, (dtype, tail) in specs.items():
        fpath = os.path.join(path, name)
        entry = files.get(name)
        if entry is None:
            raise DatasetError(f"{path}: manifest lists no {name}")
        if not os.path.isfile(fpath):
            raise DatasetError(f"{path}: {name} is missing")
        arr = np.load(fpath, mmap_mode="r")
        expected_shape = (n, *tail)
        if tuple(arr.shape) != expected_shape or list(entry.get("shape", [])) != list(expected_shape):
            raise DatasetError(f"{fpath}: shape {tuple(arr.shape)} (manifest {entry.get('shape')}), "
                               f"expected {expected_shape}")
        if arr.dtype.str != dtype or entry.get("dtype") != dtype:
            raise DatasetError(f"{fpath}: dtype {arr.dtype.str} (manifest {entry.get('dtype')}), "
                               f"expected {dtype}")
        if verify_sha256 and _sha256(fpath) != entry.get("sha256"):
            raise DatasetError(f"{fpath}: sha256 does not match the manifest (corrupt or edited)")
        arrays[name] = arr
    m = n if limit is None else min(int(limit), n)
    g = np.asarray(arrays["gains.npy"][:m])
    o = np.asarray(arrays["obs.npy"][:m])
    parts = [g, o]
    if variant in ("full", "full_airframe"):
        parts.append(np.asarray(arrays["lookahead.npy"][:m]).reshape(m, 3 * LOOKAHEAD_POINTS))
    else:
        parts.append(np.asarray(arrays["pos_err.npy"][:m]))
    if variant == "full_airframe":
        if AIRFRAME_FILE[0] in arrays:
            parts.append(np.asarray(arrays[AIRFRAME_FILE[0]][:m]))
        else:  # a single-airframe dataset: its one vehicle on every row
            one = vehicle_airframe(manifest["config"]["vehicle"], path).astype(np.float32)
            parts.append(np.broadcast_to(one, (m, len(one))))
    x = np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=np.float32)
    measures = np.asarray(arrays["measures.npy"][:m], dtype=np.float32)
    if not (np.isfinite(x).all() and np.isfinite(measures).all()):
        raise DatasetError(f"{path}: non-finite values in the inputs or measures")
    return Dataset(path=path, manifest=manifest, x=x, measures=measures,
                   crashed=np.asarray(arrays["crashed.npy"][:m]).astype(bool),
                   traj_kind=np.asarray(arrays["traj_kind.npy"][:m]))


def concat(parts: list[Dataset]) -> Dataset:
    """Several dataset folders as one training set (rows in the given order). The manifest is the
    first part's, with the joined checksum and every part under `parts`; the parts must share the
    gain bounds and the horizon settings (checked by `read_manifest` and here)."""
    if len(parts) == 1:
        return parts[0]
    first = parts[0].manifest["config"]
    for ds in parts[1:]:
        cfg = ds.manifest["config"]
        for key in ("gain_bounds", "horizon_steps", "dt_s", "lookahead_dt_s"):
            if cfg.get(key) != first.get(key):
                raise DatasetError(f"{ds.path}: config.{key} differs from {parts[0].path}'s")
    manifest = {**parts[0].manifest,
                "samples": sum(int(ds.manifest["samples"]) for ds in parts),
                "checksum": "+".join(ds.manifest["checksum"] for ds in parts),
                "parts": [dataset_info(ds) for ds in parts]}
    return Dataset(path="+".join(ds.path for ds in parts), manifest=manifest,
                   x=np.concatenate([ds.x for ds in parts]),
                   measures=np.concatenate([ds.measures for ds in parts]),
                   crashed=np.concatenate([ds.crashed for ds in parts]),
                   traj_kind=np.concatenate([ds.traj_kind for ds in parts]))


def crash_penalty(measures: np.ndarray, crashed: np.ndarray) -> np.ndarray:
    """Per-measure maximum over non-crashed samples: the target of every crashed sample."""
    if (~crashed).sum() == 0:
        raise DatasetError("no non-crashed samples to derive the crash penalty from")
    return measures[~crashed].max(axis=0).astype(np.float32)


def targets(ds: Dataset, penalty: np.ndarray) -> np.ndarray:
    """Training targets: the measures, with crashed rows replaced by `penalty`."""
    c = ds.measures.copy()
    c[ds.crashed] = penalty
    return c


def dataset_info(ds: Dataset) -> dict:
    """The `dataset` block of the model metadata."""
    cfg = ds.manifest["config"]
    gps = int(cfg.get("gains_per_state", 1))
    cmd = (f"taco-sim datagen --samples {ds.manifest['samples_total']} --seed {cfg['seed']}"
           + (f" --gains-per-state {gps}" if gps != 1 else "")
           + (" --speed {}:{}".format(*cfg["speed_m_s"]) if cfg["speed_m_s"] != [0.5, 3.0] else "")
           + (f" --closed-loop-fraction {cfg['closed_loop_fraction']}"
              if cfg.get("closed_loop_fraction", 0) else "")
           # a multi-airframe set: its mixture is the `airframes` block below (the command
           # takes it as a file)
           + (" --airframes AIRFRAMES.json" if cfg.get("airframes") else "")
           + f" --out {ds.path}")
    return {
        "path_hint": ds.path,
        "samples": int(ds.manifest["samples"]),
        "samples_used": int(ds.samples),
        "seed": int(cfg["seed"]),
        "checksum": ds.manifest["checksum"],
        "generator": ds.manifest.get("generator"),
        "generator_command": cmd,
        **({"airframes": cfg["airframes"]} if cfg.get("airframes") else {}),
        **({"parts": ds.manifest["parts"]} if "parts" in ds.manifest else {}),
        **({"policy": ds.manifest["policy"]} if ds.manifest.get("policy") else {}),
    }
