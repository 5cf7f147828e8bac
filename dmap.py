"""dmap.py: a reproducible implementation of DMAP and its baselines.

DMAP: a Distributed Morphological Attention Policy for Learning to Locomote with a
Changing Body (Chiappa, Marin Vargas, Mathis, NeurIPS 2022). One file, read top to bottom:
constants, profiles and the arch records -> I/O helpers -> the body records, morphology,
environments and the history H(t) -> replay and env workers -> networks -> SAC -> cells and
artifacts -> training -> evaluation and statistics -> the reproduce grid -> the authors' release
-> the paper's values and the tables -> figures -> benchmarks -> CLI. Each function comes after
what it calls (but for pairs that call each other: Cell and Point, Artifacts and the policy
check, `train` and RMA's Oracle), so the file also reads bottom-up.
The README states every design decision the paper leaves open; `python dmap.py --help` lists the commands.
"""
from __future__ import annotations

import collections
import contextlib
import copy
import csv
import dataclasses
import errno
import functools
import hashlib
import inspect
import io
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import click
import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


# =============================================================================================
# 1. Constants, profiles and the archs
# Owns the paper's fixed numbers (but SAC's and RMA's hyperparameters: TrainConfig's fields, section
# 7), the profiles, the arch records (ArchSpec) and the errors; uses nothing else in this file.
# =============================================================================================

T = 30                                  # history length (transitions), paper Appendix A.2
SIGMAS_TRAIN = (0.1, 0.3, 0.5)          # training perturbation levels of the paper
DEFAULT_SIGMA = 0.1                     # an env's, and `train`'s and `eval`'s, when none is given
SIGMAS_TEST = (0.1, 0.3, 0.5, 0.7)      # test perturbation levels (IID and OOD)
TESTSET_SIZE = 100                      # fixed held-out bodies per (env, sigma)
MAX_EPISODE_STEPS = 1000
MAX_SEED = 2**31 - 1    # seeds feed torch, numpy and the env workers' resets (seed + worker offsets)
MAX_NUM_ENVS = 256      # env worker processes of one trainer
ROOT = Path(__file__).resolve().parent
TESTSET_DIR = ROOT / "artifacts" / "testsets"
# Test bodies come from this entropy; training seeds are small integers, so the streams differ.
TESTSET_ENTROPY = 0x444D41505F54455354534554535F3230  # "DMAP_TESTSETS_20"
MORPH_STREAM = 1  # spawn key of an env's morphology RNG, apart from the stock joint-noise RNG
# Budgets (the README's "Training, evaluation, the grid"): TrainConfig's fields that a profile
# sets; `train` has a flag for each but the rma_ ones (phase 2's, rma cells only: set by the profile).
PROFILES = {
    "smoke": {"env_steps": 600, "utd": 0.25, "learning_starts": 300, "num_envs": 2, "buffer_size": 4000,
              "log_every": 100, "checkpoint_every": 200,
              "rma_rounds": 2, "rma_episodes": 4, "rma_epochs": 2, "rma_max_steps": 100},
    "quick": {"env_steps": 200_000, "utd": 0.25, "learning_starts": 10_000, "num_envs": 2,
              "log_every": 2000, "checkpoint_every": 10_000},
    # Oracle on hopper sigma 0.3 stands at 200-600 k env steps and hops from ~700 k (the README's
    # "History: how the budget was chosen")
    "medium": {"env_steps": 1_000_000, "utd": 0.25, "learning_starts": 10_000, "num_envs": 2,
               "log_every": 10_000, "checkpoint_every": 50_000},
    "paper": {"env_steps": 10_000_000, "utd": 0.1, "learning_starts": 10_000, "num_envs": 2,
              "log_every": 10_000, "checkpoint_every": 100_000},
}
# ...and a SAC run checkpoints at least this often in wall time, so that a crash or a lost
# machine costs a slow run (DMAP in fp32: ~25 env steps/s, 50 000 steps in ~35 min) this at most
CHECKPOINT_WALL_S = 15 * 60

# The profile of the committed results (artifacts/): the default of train, reproduce and
# figures, so that a bare command finds them. smoke is the tests'.
DEFAULT_PROFILE = "medium"

# SAC's hyperparameters and RMA phase 2's are TrainConfig's fields (section 7), with their values.
SAC_CHOICES = {"critic_loss": ("huber", "mse"), "per_priority": ("mean", "max"),
               "per_weights": ("buffer", "batch"), "time_limit": ("bootstrap", "terminal")}

PER_ALPHA, PER_BETA, PER_EPS = 0.6, 0.4, 1e-6
ATTENTIONS = ("formula", "released")  # DMAP's K: the paper's formula, or the authors' released code
DEFAULT_ATTENTION = "formula"
PRECISIONS = ("fp32", "bf16")        # of the history encoders that may run bf16 (ArchSpec.bf16: TCN, DMAP's K and V)
CONVS = ("conv1d", "banded")         # how a history encoder's fp32 conv stack runs (TemporalConv)


@dataclasses.dataclass(frozen=True)
class ArchSpec:
    """One policy of the paper (its Section 4): everything the file decides per arch. Adding an
    arch is one record here plus its nets (ARCH_NETS)."""
    label: str                  # the paper's name, in tables and legends
    color: str                  # in every figure
    column: int                 # its column in the paper's tables, left to right
    encoder: bool = False       # reads H(t) through a TemporalConv: `precision` and `conv` apply
    # bf16 by default where `bench --what update` measured a gain (interleaved, quiet machine:
    # dmap 1.84x hopper, 2.02x ant; tcn 1.25x, 1.21x); bf16_speedup: what the cost model divides
    # its update time by there; bf16_target: the speed-up over fp32 that `bench` aims at
    bf16: bool = False
    bf16_speedup: float = 1.0
    bf16_target: float = None
    banded: bool = False        # fp32 conv as banded GEMMs by default where bf16 is not native (default_conv)
    attention: bool = False     # has DMAP's K, whose computation is an option (ATTENTIONS)
    weights_of: str = None      # never trained: evaluated with this arch's weights (ablate: encoding zeroed)
    ablate: bool = False
    needs: str = None           # its training starts from this arch's cell of the same key
    phase2: bool = False        # trained by RMA's phase 2 (TrainConfig's rma_ fields), not by SAC
    # seconds per gradient update (batch 256, one thread) on the UPDATE_S_BODIES, hopper and ant
    # (18 and 36 history channels), measured on this project's 2-core machine (`bench --what
    # update`); other bodies are priced by their channel count in between (_update_s). Estimates only.
    update_s: tuple = None

    def __post_init__(self):
        if self.trainable and not self.phase2 and self.update_s is None:   # `reproduce` prices its cells
            raise ValueError(f"{self.label}: a SAC-trained arch needs update_s (bench --what update measures it)")
        if self.bf16 and self.bf16_target is None:   # `bench --what update` reports against it
            raise ValueError(f"{self.label}: a bf16 arch needs bf16_target, the update speed-up it aims at")

    @property
    def trainable(self):
        return self.weights_of is None


UPDATE_S_BODIES = ("hopper", "ant")   # where ArchSpec.update_s was measured

# RMA's phase 2 fits its adapter on batches of rma_batch_size (32), below BF16_MIN_BATCH, so bf16
# would change nothing there: it stays fp32. DMAP-ne is DMAP's actor with its encoding ablated.
ARCH = {
    "simple": ArchSpec("Simple", "#7f7f7f", 5, update_s=(0.009, 0.011)),
    "oracle": ArchSpec("Oracle", "#1f77b4", 4, update_s=(0.010, 0.012)),
    "tcn": ArchSpec("TCN", "#ff7f0e", 3, encoder=True, bf16=True, bf16_speedup=1.2, bf16_target=1.3,
                    update_s=(0.012, 0.016)),
    "rma": ArchSpec("RMA", "#9467bd", 0, encoder=True, needs="oracle", phase2=True),
    "dmap": ArchSpec("DMAP", "#2ca02c", 1, encoder=True, bf16=True, bf16_speedup=1.8, bf16_target=2.0, banded=True,
                     attention=True, update_s=(0.040, 0.080)),
    "dmap-ne": ArchSpec("DMAP-ne", "#98df8a", 2, weights_of="dmap", ablate=True),
}
ARCHS = tuple(ARCH)


def archs_with(flag):
    """The archs whose ArchSpec has `flag` set, in ARCH's order (for lists in help and errors too)."""
    return tuple(a for a, spec in ARCH.items() if getattr(spec, flag))


TRAINABLE = archs_with("trainable")
ENCODER_ARCHS = archs_with("encoder")
PAPER_ARCH_ORDER = tuple(sorted(ARCH, key=lambda a: ARCH[a].column))   # the paper's column order
# What a config written before a key existed meant (those cells were trained that way).
LEGACY_CONFIG = {"critic_loss": "mse", "per_priority": "max", "per_weights": "batch", "adam_eps": 1e-8,
                 "time_limit": "bootstrap", "attention": DEFAULT_ATTENTION, "precision": "fp32", "conv": "conv1d"}
NOT_IN_CONFIG_IDENTITY = ("checkpoint_every",)  # how often we save does not change the result
# How a run computes, not what: chosen per machine (native bf16 or not), fixed for a run's life
# (a checkpoint resumes as it started), and no part of which result a cell is.
HOW_IT_RUNS = ("precision", "conv")


class DmapError(ValueError):
    """Bad input or a corrupt file: the CLI prints the message as one line and exits 1."""


def check_choice(name, value, allowed):
    if value not in allowed:
        raise DmapError(f"unknown {name} {value!r}: choose from {', '.join(map(str, allowed))}")
    return value


# =============================================================================================
# 2. I/O helpers
# Owns atomic writes (umask modes), checked reads of our JSON and torch files, quiet C output and
# the lines of a Markdown table. Uses section 1.
# =============================================================================================

@contextlib.contextmanager
def _quiet_stdout():
    """Keep C code's prints off the terminal: PyBullet's banner on import and `argv[0]=` on
    connect, the profiler's start/stop lines."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
        yield
    finally:
        for fd, copy_fd in zip((1, 2), saved):
            os.dup2(copy_fd, fd)
            os.close(copy_fd)


def md_lines(header, rows):
    """A Markdown table's lines: the header, its rule, a line per row (cells already text)."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(map(str, row)) + " |" for row in rows]


def current_umask():
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path, data):
    """Write bytes or text to path via a temp file + rename: a crash leaves the old file or none."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~current_umask())   # mkstemp makes 0600; a plain open would honour the umask
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def read_json(path, fix):
    """A JSON file of ours; a truncated or edited one is one clear error that says `fix`."""
    try:
        data = json.loads(Path(path).read_text())
    except ValueError as e:
        raise DmapError(f"{path} is corrupt ({e}): {fix}") from None
    if not isinstance(data, dict):
        raise DmapError(f"{path} is corrupt (a JSON {type(data).__name__}, not an object): {fix}")
    return data


POLICY_FIX = "restore it from git, or retrain the cell with --force"


def _torch_load(path, data=None, fix="delete it and rerun (a checkpoint restarts its cell from scratch)", peek=False):
    """torch.load of our own files (or of `data`, the bytes read from `path`); a truncated or
    foreign file is one clear error that says `fix`. peek=True maps the tensors from the file
    instead of reading them (mmap), for a look at a checkpoint's config: never write to them."""
    try:
        return torch.load(path if data is None else io.BytesIO(data), map_location="cpu", weights_only=True,
                          mmap=peek and data is None)
    except Exception as e:  # noqa: BLE001  (zip, pickle and OS errors all mean the same here)
        raise DmapError(f"{path} is corrupt or truncated ({type(e).__name__}): {fix}") from None


def save_torch_atomic(path, obj):
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    write_atomic(path, buffer.getvalue())
    return hashlib.sha256(buffer.getvalue()).hexdigest()


# =============================================================================================
# 3. Morphology and environments
# Owns the perturbation groups, the perturbed MJCF, the gymnasium envs, the history H(t) a policy
# reads, make_env and the test sets. Uses sections 1-2 and pybullet_envs_gymnasium's robots and rewards.
# =============================================================================================

with _quiet_stdout():
    import pybullet  # noqa: E402  (kept beside the code that uses it)
    import pybullet_data  # noqa: E402
    import pybullet_envs_gymnasium  # noqa: E402,F401  (registers the stock *BulletEnv-v0 ids)
    from pybullet_envs_gymnasium import gym_locomotion_envs as stock_envs  # noqa: E402
    from pybullet_envs_gymnasium import robot_locomotors as stock_robots  # noqa: E402


_BASE_STATE = ("elevation", "sin_alpha", "cos_alpha", "v_x", "v_y", "v_z", "roll", "pitch")


def _state_names(joints, contacts):
    """Observation channel names in vector order (paper Table "State and action components"):
    the base, each joint's angle and velocity, each foot's contact; the heatmaps label K with them."""
    return _BASE_STATE + tuple(f"{j}_{q}" for j in joints for q in ("angle", "velocity")) + contacts


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """One body of the paper (its Section 4.1): everything the file decides per body. Adding a body
    is one record in ENV; its robot and env classes are built from the record (morph_env_class)."""
    label: str
    key: int                 # fixed for good: the spawn key of its test bodies, so records may be reordered
    stock: str               # the stock PyBullet robot (robot_locomotors.<stock>), perturbed, with its
                             # env <stock>BulletEnv and that env's reward
    gym_id: str              # ours, registered with gymnasium
    xml: str                 # the stock MJCF, in pybullet_data
    # The perturbation parameters p, each (name, kind, geoms). "thickness" scales the
    # capsule/sphere radius of the geoms by (1+p); "length" scales each geom's segment by (1+p)
    # about its body's joint, and moves what hangs from the segment (child bodies, other geoms of
    # the body) with it. Order = the paper's Table "Perturbation parameters": thickness first.
    morphology: tuple
    state_names: tuple
    action_names: tuple      # = the joints, in the action vector's order
    replay_size: int = 300_000
    prioritized: bool = True  # PER, as the paper has it for all but the Ant
    # Walker and Hopper: the episode ends when the torso falls below 0.64 x its start height (0.8
    # for the stock body, the stock rule) or pitches past 1 rad (the authors' code)
    upright: bool = False
    # (parameters, floor, from sigma): sampled p of these parameters clipped from below at `floor`
    # for training sigmas >= `from sigma` (Half Cheetah, paper Appendix A.3)
    floor: tuple = ()
    # {profile: env steps} where this body needs more than the profile's to leave the standing
    # phase, at the profile's UTD (chosen from training curves: the README's pilots of the σ = 0.3 row)
    env_steps: dict = dataclasses.field(default_factory=dict)

    @property
    def names(self):
        return tuple(name for name, _, _ in self.morphology)

    @property
    def stock_id(self):
        """The stock gymnasium id: the unperturbed body our p = 0 replays."""
        return f"{self.stock}BulletEnv-v0"

    @property
    def dims(self):
        """(N_S, N_A, N_M): state channels, actions, morphology parameters."""
        return len(self.state_names), len(self.action_names), len(self.morphology)


_ANT_JOINTS = ("front_left_hip", "front_left_ankle", "front_right_hip", "front_right_ankle",
               "back_left_hip", "back_left_ankle", "back_right_hip", "back_right_ankle")
_CHEETAH_JOINTS = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
_WALKER_JOINTS = ("thigh", "leg", "foot", "thigh_left", "leg_left", "foot_left")
# The Ant's legs carry ant.xml's names, which do not match where they sit on a body rewarded for
# +x: front_right is at (-0.2, +0.2), rear left; left_back rear right; right_back front right.
ENV = {
    "ant": EnvSpec(
        "Ant", 0, "Ant", "dmap/AntMorph-v0", "ant.xml", (
            ("torso_thickness", "thickness", ("torso_geom",)),
            ("front_left_leg_thickness", "thickness", ("aux_1_geom", "left_leg_geom", "left_ankle_geom")),
            ("front_right_leg_thickness", "thickness", ("aux_2_geom", "right_leg_geom", "right_ankle_geom")),
            ("back_left_leg_thickness", "thickness", ("aux_3_geom", "back_leg_geom", "third_ankle_geom")),
            ("back_right_leg_thickness", "thickness",
             ("aux_4_geom", "rightback_leg_geom", "fourth_ankle_geom")),
            ("front_left_leg_length", "length", ("left_leg_geom", "left_ankle_geom")),
            ("front_right_leg_length", "length", ("right_leg_geom", "right_ankle_geom")),
            ("back_left_leg_length", "length", ("back_leg_geom", "third_ankle_geom")),
            ("back_right_leg_length", "length", ("rightback_leg_geom", "fourth_ankle_geom")),
        ), _state_names(_ANT_JOINTS, ("front_left_foot_contact", "front_right_foot_contact",
                                      "back_left_foot_contact", "back_right_foot_contact")),
        _ANT_JOINTS, replay_size=1_000_000, prioritized=False),
    "half_cheetah": EnvSpec(
        "Half Cheetah", 1, "HalfCheetah", "dmap/HalfCheetahMorph-v0", "half_cheetah.xml", (
            ("head_thickness", "thickness", ("head",)),
            ("torso_thickness", "thickness", ("torso",)),
            ("back_leg_thickness", "thickness", ("bthigh", "bshin", "bfoot")),
            ("front_leg_thickness", "thickness", ("fthigh", "fshin", "ffoot")),
            ("torso_length", "length", ("torso",)),
            ("back_leg_length", "length", ("bthigh", "bshin", "bfoot")),
            ("front_leg_length", "length", ("fthigh", "fshin", "ffoot")),
        ), _state_names(_CHEETAH_JOINTS, tuple(f"{part}_contact" for part in
                                               ("ffoot", "fshin", "fthigh", "bfoot", "bshin", "bthigh"))),
        _CHEETAH_JOINTS,
        # very light limbs at sigma >= 0.5 let the simulator "fly" (paper Appendix A.3)
        floor=(("back_leg_thickness", "front_leg_thickness", "back_leg_length", "front_leg_length"), -0.3, 0.5)),
    "walker": EnvSpec(  # one parameter drives the left and the right limb alike
        "Walker", 2, "Walker2D", "dmap/WalkerMorph-v0", "walker2d.xml", (
            ("torso_thickness", "thickness", ("torso_geom",)),
            ("leg_thickness", "thickness", ("thigh_geom", "leg_geom", "thigh_left_geom", "leg_left_geom")),
            ("foot_thickness", "thickness", ("foot_geom", "foot_left_geom")),
            ("leg_length", "length", ("thigh_geom", "leg_geom", "thigh_left_geom", "leg_left_geom")),
            ("foot_length", "length", ("foot_geom", "foot_left_geom")),
        ), _state_names(_WALKER_JOINTS, ("foot_contact", "foot_left_contact")), _WALKER_JOINTS,
        # Simple at 1 M stands (training speed ~0 from 200 k on); 2 M: the most a DMAP cell fits in
        # 6 h of one core with native bf16, by the cost model (alone on the core)
        upright=True, env_steps={"medium": 2_000_000}),
    "hopper": EnvSpec(
        "Hopper", 3, "Hopper", "dmap/HopperMorph-v0", "hopper.xml", (
            ("torso_thickness", "thickness", ("torso_geom",)),
            ("leg_thickness", "thickness", ("thigh_geom", "leg_geom")),
            ("foot_thickness", "thickness", ("foot_geom",)),
            ("leg_length", "length", ("thigh_geom", "leg_geom")),
            ("foot_length", "length", ("foot_geom",)),
        ), _state_names(("thigh", "leg", "foot"), ("foot_contact",)), ("thigh", "leg", "foot"), upright=True),
}
ENV_NAMES = tuple(ENV)
CLEARANCE_REACH = 2.0   # m: MorphEnv.ground_clearance looks no further (every body is smaller)
LENGTH_FLOOR = 0.01  # p = -1 on a length leaves a 1 % stub: an amputated limb, a valid body


def check_env_name(env_name):
    if env_name not in ENV:
        raise DmapError(f"unknown env {env_name!r}: choose one of {', '.join(ENV_NAMES)}")
    return env_name


def check_sigma(sigma):
    if not (isinstance(sigma, (int, float)) and 0.0 <= float(sigma) < 1.0):
        raise DmapError(f"sigma must lie in [0, 1), got {sigma!r}")
    return float(sigma)


def check_morphology(env_name, p):
    """A morphology vector for `env_name`: the right length, finite, |p| <= 1, radii > 0."""
    names = ENV[env_name].names
    p = np.asarray(p, dtype=np.float64)
    if p.shape != (len(names),):
        raise DmapError(f"{env_name} morphology needs {len(names)} values ({', '.join(names)}), "
                        f"got shape {p.shape}")
    if not np.all(np.isfinite(p)) or np.any(np.abs(p) > 1.0):
        raise DmapError(f"{env_name} morphology values must be finite and in [-1, 1], got {p.tolist()}")
    thick = np.array([kind == "thickness" for _, kind, _ in ENV[env_name].morphology])
    if np.any(p[thick] <= -1.0):
        raise DmapError(f"{env_name} thickness must stay > -1 (a radius of zero is no body), "
                        f"got {p.tolist()}")
    return p


def sample_morphology(env_name, sigma, rng, n=None):
    """Uniform in [-sigma, sigma] per parameter, then the record's floor (HalfCheetah's limbs at
    -0.3 for sigma >= 0.5)."""
    spec = ENV[env_name]
    p = rng.uniform(-sigma, sigma, size=len(spec.names) if n is None else (n, len(spec.names)))
    if spec.floor and sigma >= spec.floor[2]:
        limbs = [spec.names.index(name) for name in spec.floor[0]]
        p[..., limbs] = np.maximum(p[..., limbs], spec.floor[1])
    return p


# --- The perturbed MJCF --------------------------------------------------------------------
# Geometry works on the stock XML at zero joint angles. Hopper and Walker use global
# coordinates (every point absolute); Ant and HalfCheetah local ones (relative to the body).
def _vec(text):
    return np.array([float(x) for x in text.split()])


def _fmt(v):
    return " ".join(repr(float(x)) for x in v)


def _rotate(v, axisangle, degrees):
    """Rodrigues' rotation of v about axisangle = (axis, angle)."""
    axis, angle = axisangle[:3] / np.linalg.norm(axisangle[:3]), axisangle[3]
    angle = math.radians(angle) if degrees else angle
    return (v * math.cos(angle) + np.cross(axis, v) * math.sin(angle)
            + axis * np.dot(axis, v) * (1 - math.cos(angle)))


def _segment(geom, degrees):
    """The two end points of a capsule (fromto, or pos + axisangle + half-length)."""
    if "fromto" in geom.attrib:
        v = _vec(geom.get("fromto"))
        return v[:3], v[3:]
    pos, half = _vec(geom.get("pos", "0 0 0")), _vec(geom.get("size"))[1]
    axis = _rotate(np.array([0.0, 0.0, half]), _vec(geom.get("axisangle", "0 0 1 0")), degrees)
    return pos - axis, pos + axis


def _body_origin(body, is_global):
    """The point a segment scales about: its body's (first real) joint, or the body frame."""
    if not is_global:
        return np.zeros(3)
    joints = [j for j in body.findall("joint") if not j.get("name", "").startswith("ignore")]
    return _vec(joints[0].get("pos")) if joints else np.zeros(3)


def _closest_on_segment(c, a, b):
    ab = b - a
    t = np.clip(np.dot(c - a, ab) / np.dot(ab, ab), 0.0, 1.0)
    return a + t * ab


def _translate(elem, d, is_global):
    """Move a child body (with all it carries) or a geom by d."""
    if not is_global:
        if "fromto" in elem.attrib:
            v = _vec(elem.get("fromto"))
            elem.set("fromto", _fmt(np.concatenate([v[:3] + d, v[3:] + d])))
        else:
            elem.set("pos", _fmt(_vec(elem.get("pos", "0 0 0")) + d))
        return
    for e in elem.iter():
        if "fromto" in e.attrib:
            v = _vec(e.get("fromto"))
            e.set("fromto", _fmt(np.concatenate([v[:3] + d, v[3:] + d])))
        elif "pos" in e.attrib and e.tag in ("geom", "joint", "body"):
            e.set("pos", _fmt(_vec(e.get("pos")) + d))


def _attach_point(elem, is_global):
    if elem.tag == "geom":
        return _vec(elem.get("pos", "0 0 0"))
    if is_global:
        return _vec(elem.find("joint").get("pos"))
    return _vec(elem.get("pos", "0 0 0"))


def _scale_length(body, geom, s, is_global, degrees):
    """Scale geom's segment by s about the body's joint; what hangs from it moves with it."""
    o = _body_origin(body, is_global)
    a, b = _segment(geom, degrees)
    hanging = [c for c in body if c.tag == "body"] + [g for g in body.findall("geom") if g is not geom]
    moves = [(c, (s - 1.0) * (_closest_on_segment(_attach_point(c, is_global), a, b) - o))
             for c in hanging]
    if "fromto" in geom.attrib:
        geom.set("fromto", _fmt(np.concatenate([o + s * (a - o), o + s * (b - o)])))
    else:
        size = _vec(geom.get("size"))
        geom.set("pos", _fmt(o + s * (_vec(geom.get("pos", "0 0 0")) - o)))
        geom.set("size", _fmt([size[0], size[1] * s]))
    for c, d in moves:
        _translate(c, d, is_global)


def _lowest_point(root, is_global, degrees):
    """Lowest z of the body at zero joint angles (capsule/sphere surfaces)."""
    lowest = np.inf

    def walk(body, offset):
        nonlocal lowest
        offset = offset if is_global else offset + _vec(body.get("pos", "0 0 0"))
        for g in body.findall("geom"):
            r = _vec(g.get("size"))[0]
            if g.get("type") == "sphere":
                z = [(offset + _vec(g.get("pos", "0 0 0")))[2]]
            else:
                z = [(offset + e)[2] for e in _segment(g, degrees)]
            lowest = min(lowest, min(z) - r)
        for child in body.findall("body"):
            walk(child, offset)

    walk(root, np.zeros(3))
    return lowest


_STOCK_XML = {}


def _stock_tree(env_name):
    if env_name not in _STOCK_XML:
        path = Path(pybullet_data.getDataPath()) / "mjcf" / ENV[env_name].xml
        _STOCK_XML[env_name] = ET.parse(path)
    return _STOCK_XML[env_name]


def perturbed_mjcf(env_name, p):
    """The stock MJCF of env_name with morphology p applied: (XML text, vertical lift).

    The body is then moved vertically so that its lowest point sits where the stock body's
    does: raised by leg lengthening (no body starts inside the floor) and lowered by shortening,
    so a short-legged body starts standing rather than falling,
    and "0.64 x its initial z" is measured on the body's own standing height.
    """
    p = check_morphology(env_name, p)
    tree = copy.deepcopy(_stock_tree(env_name))
    compiler = tree.getroot().find("compiler")
    is_global = compiler.get("coordinate") == "global"
    degrees = compiler.get("angle", "degree") == "degree"
    world = tree.getroot().find("worldbody")
    root = world.find("body")
    parent = {c: b for b in world.iter("body") for c in b}
    geoms = {g.get("name"): g for g in world.iter("geom")}
    stock_lowest = _lowest_point(root, is_global, degrees)
    for (_, kind, names), value in zip(ENV[env_name].morphology, p):
        for name in names:
            g = geoms[name]
            if kind == "thickness":
                size = _vec(g.get("size"))
                size[0] *= 1.0 + value
                g.set("size", _fmt(size))
            else:
                _scale_length(parent[g], g, max(1.0 + value, LENGTH_FLOOR), is_global, degrees)
    lift = np.array([0.0, 0.0, stock_lowest - _lowest_point(root, is_global, degrees)])
    if lift[2] != 0.0:
        _translate(root, lift, is_global)
    return ET.tostring(tree.getroot(), encoding="unicode"), float(lift[2])


@contextlib.contextmanager
def _mjcf_file(text):
    """PyBullet loads MJCF from a path only: a private temp file, removed once loaded."""
    fd, path = tempfile.mkstemp(suffix=".xml", prefix="dmap_body_",
                                dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        yield path
    finally:
        os.unlink(path)


# --- Robots and envs --------------------------------------------------------------------------
# The stock robot loads its MJCF once; ours loads the perturbed one at every reset by pointing
# the stock loader at a fresh file (os.path.join keeps an absolute path as it is).
class MorphRobot:
    """Mixin over a stock robot: `xml` is the body to load at the next reset; its per-step calls
    to PyBullet batched."""
    xml = None
    upright = False   # its record's rule

    def __init__(self):
        super().__init__()
        self.torso_name = self.robot_name
        self._batch = None

    def reset(self, bullet_client):
        for body in self.objects:
            bullet_client.removeBody(body)
        # The env's addToScene(floor) renamed the robot after the floor: undo it, or the
        # torso is not found in the new body.
        self.robot_body, self.doneLoading, self.robot_name = None, 0, self.torso_name
        with _mjcf_file(self.xml) as path:
            self.model_xml = path
            return super().reset(bullet_client)

    def addToScene(self, bullet_client, bodies):
        self._batch = None   # new parts or a new body: batch() reads them again
        return super().addToScene(bullet_client, bodies)

    def batch(self):
        """The loaded body's joints and parts as index arrays, built at the first calc_state after
        each addToScene (the stock reset has set each joint's power_coef by then): what the stock
        robot asks PyBullet one joint and one part at a time."""
        if self._batch is None:
            joints, parts = self.ordered_joints, list(self.parts.values())
            assert len({j.bodies[j.bodyIndex] for j in joints}) == 1, "joints on one body: one getJointStates"
            groups = {}   # parts by (body, is its base): one PyBullet call each
            for k, part in enumerate(parts):
                groups.setdefault((part.bodies[part.bodyIndex], part.bodyPartIndex == -1), []).append(k)
            self._batch = {
                "body": joints[0].bodies[joints[0].bodyIndex], "joints": [j.jointIndex for j in joints],
                "lower": np.array([j.lowerLimit for j in joints]),
                "span": np.array([j.upperLimit - j.lowerLimit for j in joints]),
                "power": self.power * np.array([j.power_coef for j in joints]), "n_parts": len(parts),
                "groups": [(body, base, rows, [parts[k].bodyPartIndex for k in rows])
                           for (body, base), rows in groups.items()]}
        return self._batch

    def apply_action(self, a):
        """The stock torques (power x power_coef x clip(a)), set in one call."""
        assert np.isfinite(a).all()
        b = self.batch()
        self._p.setJointMotorControlArray(b["body"], b["joints"], pybullet.TORQUE_CONTROL,
                                          forces=b["power"] * np.clip(a, -1, +1).astype(np.float64))

    def calc_state(self):
        """The stock WalkerBase.calc_state, bit for bit (test), its joint and part loops batched:
        one getJointStates and one getLinkStates where the stock robot calls PyBullet per joint and
        per part (the most of an env step outside the physics)."""
        b, client = self.batch(), self._p
        # getJointStates: per joint (position, speed, reaction forces, torque); zip(*) transposes it in C
        q, qd = itertools.islice(zip(*client.getJointStates(b["body"], b["joints"])), 2)
        j = np.empty((len(q), 2), dtype=np.float32)   # per joint: position scaled to [-1, 1] between its limits, speed / 10
        j[:, 0], j[:, 1] = 2 * (np.array(q) - b["lower"]) / b["span"] - 1.0, 0.1 * np.array(qd)
        j = j.ravel()
        self.joint_speeds, self.joints_at_limit = j[1::2], np.count_nonzero(np.abs(j[0::2]) > 0.99)
        parts_xyz = np.empty((b["n_parts"], 3))
        for body, base, rows, links in b["groups"]:
            parts_xyz[rows] = (client.getBasePositionAndOrientation(body)[0] if base else
                               [state[0] for state in client.getLinkStates(body, links)])
        torso = self.robot_body.get_pose()   # one read where the stock robot reads it three times
        self.body_xyz = (parts_xyz[:, 0].mean(), parts_xyz[:, 1].mean(), torso[2])   # torso z: the more telling
        self.body_real_xyz, self.body_rpy = torso[:3], pybullet.getEulerFromQuaternion(torso[3:])
        z = self.body_xyz[2]
        if self.initial_z is None:
            self.initial_z = z
        roll, pitch, yaw = self.body_rpy
        dy, dx = self.walk_target_y - self.body_xyz[1], self.walk_target_x - self.body_xyz[0]
        self.walk_target_theta, self.walk_target_dist = np.arctan2(dy, dx), np.linalg.norm([dy, dx])
        angle_to_target = self.walk_target_theta - yaw
        to_torso = np.array([[np.cos(-yaw), -np.sin(-yaw), 0], [np.sin(-yaw), np.cos(-yaw), 0], [0, 0, 1]])
        vx, vy, vz = np.dot(to_torso, self.robot_body.speed())   # the speed in the torso's heading
        more = np.array([z - self.initial_z, np.sin(angle_to_target), np.cos(angle_to_target),
                         0.3 * vx, 0.3 * vy, 0.3 * vz, roll, pitch], dtype=np.float32)
        return np.clip(np.concatenate([more, j, self.feet_contact]), -5, +5)

    def alive_bonus(self, z, pitch):
        if self.upright:   # relative to the perturbed body's own start height
            return +1 if z > 0.64 * self.initial_z and abs(pitch) < 1.0 else -1
        return super().alive_bonus(z, pitch)


class MorphEnv:
    """Mixin over a stock PyBullet locomotion env: a new body, sampled or given, per episode.

    reset(seed, options={"morphology": p}) sets a body; without it p ~ U[-sigma, sigma].
    info["morphology"] holds the applied p (order: ENV[env_name].names).
    """
    env_name = None
    # Headless by design (DIRECT client); rgb_array renders on PyBullet's CPU renderer.
    metadata = {"render_modes": ["rgb_array"], "render_fps": 60}

    def __init__(self, sigma=DEFAULT_SIGMA, render_mode=None):
        self.sigma = check_sigma(sigma)
        super().__init__(render_mode=render_mode)
        self.robot = self.robot_class()
        self.robot.np_random = self.np_random
        self.morphology = np.zeros(len(ENV[self.env_name].names))
        self._morph_rng, self._lift, self._masses = None, 0.0, None

    def reset(self, *, seed=None, options=None):
        if seed is not None or self._morph_rng is None:
            # A stream apart from the stock joint noise, so p = 0 replays the stock env exactly.
            self._morph_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(MORPH_STREAM,)))
        if options and options.get("morphology") is not None:
            p = check_morphology(self.env_name, options["morphology"])
        else:
            p = sample_morphology(self.env_name, self.sigma, self._morph_rng)
        self.robot.xml, self._lift = perturbed_mjcf(self.env_name, p)
        with _quiet_stdout() if self.physicsClientId < 0 else contextlib.nullcontext():
            obs, info = self._reset_scene(seed, options)
        self.morphology = p
        self._x0, self._steps = float(self.robot.body_real_xyz[0]), 0
        self._masses = None   # the new body has the old one's id
        return obs, {"morphology": p.copy()}

    def _reset_scene(self, seed, options):
        """The stock WalkerBaseBulletEnv.reset without its snapshot of the world: it saves one at
        the first reset and restores it at every other, which here would bring back the previous
        body (saving one only to drop it took 1.4-2.5 ms a reset). Its two rendering toggles around
        the floor's addToScene are left out too: they end where they began."""
        obs, info = stock_envs.MJCFBaseBulletEnv.reset(self, seed=seed, options=options)
        self.parts, self.jdict, self.ordered_joints, self.robot_body = self.robot.addToScene(
            self._p, self.stadium_scene.ground_plane_mjcf)
        self.ground_ids = {(self.parts[f].bodies[self.parts[f].bodyIndex], self.parts[f].bodyPartIndex)
                           for f in self.foot_ground_object_names}
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._steps += 1
        info.update(morphology=self.morphology.copy(), **self.gait())
        return obs, reward, terminated, truncated, info

    def gait(self):
        """The torso's forward distance (m) since reset and its mean speed (m/s): the reward is ~1
        per step for staying up plus this speed, so a return of ~900 can be a body that stands."""
        distance = float(self.robot.body_real_xyz[0]) - self._x0
        return {"distance": distance, "speed": distance / (self._steps * self.scene.dt)}

    def set_morphology(self, p):
        """Switch to body p mid-episode: joint states, the base's orientation and velocities carry
        over, and the base is shifted up or down so that the new body's lowest point is as far from
        the ground as the old one's was: kept where it was, longer legs would start inside the floor
        (up to 0.2 m deep on Ant σ 0.3 test bodies) and be thrown out of it at metres per second."""
        p = check_morphology(self.env_name, p)
        robot, client = self.robot, self._p
        body = robot.objects[0]
        moving = [j for j in range(client.getNumJoints(body))
                  if client.getJointInfo(body, j)[2] != pybullet.JOINT_FIXED]
        joints = [(j, *client.getJointState(body, j)[:2]) for j in moving]
        base = client.getBasePositionAndOrientation(body), client.getBaseVelocity(body)
        clearance = self.ground_clearance()
        start_z = robot.initial_z - self._lift
        contacts = robot.feet_contact.copy()   # the stock reset zeroes them; the feet touch as before
        robot.xml, self._lift = perturbed_mjcf(self.env_name, p)
        robot.reset(client)  # the stock reset: load, power coefficients, feet, new joint noise
        body = robot.objects[0]
        for j, q, qd in joints:
            client.resetJointState(body, j, q, qd)
        client.resetBasePositionAndOrientation(body, *base[0])   # the old pose, to measure the new body in it
        (x, y, z), orientation = base[0]
        client.resetBasePositionAndOrientation(body, (x, y, z + clearance - self.ground_clearance()), orientation)
        client.resetBaseVelocity(body, *base[1])
        robot.initial_z = start_z + self._lift
        self.parts, self.jdict, self.ordered_joints, self.robot_body = robot.addToScene(
            client, self.stadium_scene.ground_plane_mjcf)
        robot.feet_contact[:] = contacts
        state = robot.calc_state()
        self.potential = robot.calc_potential()  # no reward for the jump of the body's centre
        self.morphology = p
        self._masses = None   # PyBullet gives the new body the old id
        return state.astype(np.float32)

    def ground_clearance(self, reach=CLEARANCE_REACH):
        """The signed distance (m) from the body to the floor, negative inside it (PyBullet's
        closest points, no simulation step); `reach` where the body is further than that."""
        body = self.robot.objects[0]
        return min((c[8] for ground in self.stadium_scene.ground_plane_mjcf
                    for c in self._p.getClosestPoints(body, ground, reach)), default=reach)

    def link_masses(self):
        """Every link's mass, the base's first, read from PyBullet once per body (com_xy)."""
        if self._masses is None:
            body = self.robot.objects[0]
            self._masses = np.array([self._p.getDynamicsInfo(body, j)[0]
                                     for j in range(-1, self._p.getNumJoints(body))])
        return self._masses


def morph_env_class(env_name):
    """The env class of a record: MorphEnv over the stock <stock>BulletEnv, its robot a MorphRobot
    over the stock robot, named after the record (half_cheetah: HalfCheetahMorphEnv)."""
    spec, title = ENV[env_name], "".join(word.title() for word in env_name.split("_"))
    robot = type(f"{title}MorphRobot", (MorphRobot, getattr(stock_robots, spec.stock)),
                 {"upright": spec.upright, "__module__": __name__})
    return type(f"{title}MorphEnv", (MorphEnv, getattr(stock_envs, f"{spec.stock}BulletEnv")),
                {"env_name": env_name, "robot_class": robot, "__module__": __name__})


ENV_CLASSES = {name: morph_env_class(name) for name in ENV}
for _name, _cls in ENV_CLASSES.items():
    if ENV[_name].gym_id not in gym.registry:
        gym.register(ENV[_name].gym_id, entry_point=_cls, max_episode_steps=MAX_EPISODE_STEPS,
                     kwargs={"sigma": DEFAULT_SIGMA})


# --- The history H(t) and the env a policy sees ------------------------------------------------

class HistoryWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Observation {"state": s_t, "prev_action": a_{t-1}, "history": H(t)}.

    H(t) has shape (C, T) with C = N_S + N_A: row i is channel i (states, then actions),
    column T-1 the newest pair (s_{t-1}, a_{t-1}); before the episode start it is zero.
    """

    def __init__(self, env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        n_s, n_a = env.observation_space.shape[0], env.action_space.shape[0]
        self.observation_space = gym.spaces.Dict({
            "state": env.observation_space,
            "prev_action": gym.spaces.Box(-1.0, 1.0, (n_a,), np.float32),
            "history": gym.spaces.Box(-np.inf, np.inf, (n_s + n_a, T), np.float32),
        })
        # A ring written twice (columns i and i + T), so the last T pairs are always one slice.
        self._ring = np.zeros((n_s + n_a, 2 * T), np.float32)
        self._i = 0
        self._state = self._prev = None

    def _obs(self):
        return {"state": self._state.copy(), "prev_action": self._prev.copy(),
                "history": self._ring[:, self._i:self._i + T].copy()}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._ring[:] = 0.0
        self._i = 0
        self._state, self._prev = obs, np.zeros(self.action_space.shape, np.float32)
        return self._obs(), info

    def set_morphology(self, p):
        """The body switched mid-episode (MorphEnv.set_morphology): the new body's s_t, while H(t)
        keeps the pairs of the old one (what an adapting policy sees); returns the observation."""
        self._state = self.env.unwrapped.set_morphology(p)
        return self._obs()

    def step(self, action):
        action = np.asarray(action, np.float32)
        obs, reward, terminated, truncated, info = self.env.step(action)
        pair = np.concatenate([self._state, action])
        self._ring[:, self._i] = pair
        self._ring[:, self._i + T] = pair
        self._i = (self._i + 1) % T
        self._state, self._prev = obs, action
        return self._obs(), reward, terminated, truncated, info


def make_env(env_name, sigma=DEFAULT_SIGMA, history=True, max_episode_steps=MAX_EPISODE_STEPS):
    """The registered env (1000-step limit), wrapped to give (s_t, a_{t-1}, H(t)) if history."""
    env = gym.make(ENV[check_env_name(env_name)].gym_id, sigma=check_sigma(sigma),
                   max_episode_steps=max_episode_steps)
    return HistoryWrapper(env) if history else env


# --- Fixed test sets ---------------------------------------------------------------------------
# Two families: "ours", drawn once from TESTSET_ENTROPY (the default of every command), and
# "paper", the authors' released test bodies (amathislab/dmap), read from their MJCF files by
# `import-paper` and stored beside ours with their provenance.
TESTSETS = ("ours", "paper")


def testset_path(env_name, sigma, testset="ours"):
    folder = TESTSET_DIR if check_choice("test set", testset, TESTSETS) == "ours" else TESTSET_DIR / testset
    return folder / f"{env_name}_sigma{sigma}.json"


def _testset_checksum(env_name, sigma, names, bodies):
    content = json.dumps({"env": env_name, "sigma": sigma, "parameter_names": list(names),
                          "bodies": bodies}, sort_keys=True)
    return hashlib.sha256(content.encode()).hexdigest()


def testset_text(env_name, sigma, bodies, provenance):
    """A test set file: a header (provenance: {"generator": ...} or {"source": {...}}, then the
    checksum), one body per line."""
    names = ENV[env_name].names
    lines = ",\n".join("    " + json.dumps(b) for b in bodies)
    header = {"env": env_name, "sigma": sigma, "parameter_names": list(names), **provenance,
              "sha256": _testset_checksum(env_name, sigma, names, bodies)}
    return json.dumps(header, indent=2)[:-2] + ',\n  "bodies": [\n' + lines + "\n  ]\n}\n"


def make_testset(env_name, sigma):
    """TESTSET_SIZE bodies from a stream keyed by (env, sigma) under TESTSET_ENTROPY (no training seed)."""
    key = (ENV[env_name].key, SIGMAS_TEST.index(sigma))
    rng = np.random.default_rng(np.random.SeedSequence(TESTSET_ENTROPY, spawn_key=key))
    bodies = np.round(sample_morphology(env_name, sigma, rng, n=TESTSET_SIZE), 6).tolist()
    return testset_text(env_name, sigma, bodies, {
        "generator": f"numpy PCG64(SeedSequence({TESTSET_ENTROPY:#x}, spawn_key={key})), "
                     "sample_morphology, rounded to 6 decimals"})


def write_testsets(force=False):
    """Generate the missing test sets (a new body's), or with force every one. Each set has its
    own stream (the body's key, sigma), so a new body leaves every other body's sets as they are."""
    paths = {(e, s): testset_path(e, s) for e in ENV_NAMES for s in SIGMAS_TEST}
    todo = {k: p for k, p in paths.items() if force or not p.exists()}
    if not todo:
        first = next(iter(paths.values())).relative_to(ROOT)
        raise DmapError(f"all {len(paths)} test set files exist (e.g. {first}); "
                        "they are fixed for every result: pass --force to regenerate them anyway")
    for (e, s), path in todo.items():
        write_atomic(path, make_testset(e, s))
    return list(todo.values())


def load_testset(env_name, sigma, testset="ours"):
    """The (100, n_params) test bodies and their checksum; a missing or edited file is an error."""
    path = testset_path(check_env_name(env_name), sigma, testset)
    if not path.exists():   # a body added to ENV has none yet: `testsets` makes ours; the paper has none
        raise DmapError(f"test set {path.relative_to(ROOT)} is missing: restore it with "
                        f"`git checkout -- artifacts/testsets` (regenerating changes every result)"
                        + ("; the authors' release has the paper's four bodies only" if testset == "paper" else
                           "; a body new to dmap.py gets its own with `python dmap.py testsets`"))
    try:
        data = json.loads(path.read_text())
        names, bodies = tuple(data["parameter_names"]), data["bodies"]
        ok = (data["env"] == env_name and data["sigma"] == sigma and names == ENV[env_name].names
              and data["sha256"] == _testset_checksum(env_name, sigma, names, bodies))
    except (ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        raise DmapError(f"test set {path.relative_to(ROOT)} was edited or is corrupt (checksum "
                        f"mismatch): restore it with `git checkout -- artifacts/testsets`")
    return np.array(bodies, dtype=np.float64), data["sha256"]


# =============================================================================================
# 4. Replay and env workers
# Owns the replay buffer (histories gathered by index), the prioritised sum tree and the
# env worker processes with their process-wide settings (malloc's too). Uses sections 1 and 3.
# =============================================================================================

def _last_of_each(idx, value):
    """The distinct indices of idx with the value of each one's last occurrence. A batch sampled
    with replacement repeats slots; an indexed write with repeats is undefined (on CUDA any copy
    may win, run to run), and the CPU's serial write keeps the last one: so do we, everywhere."""
    uniq, inverse = torch.unique(idx, return_inverse=True)
    if len(uniq) == len(idx):
        return idx, value
    position = torch.arange(len(idx), device=idx.device)
    last = torch.zeros(len(uniq), dtype=torch.long, device=idx.device).scatter_reduce_(
        0, inverse, position, "amax", include_self=False)
    return uniq, value[last]


class SumTree:
    """Priorities in a 64-ary sum tree (float64, on the replay's device); batched O(log n) ops.

    Wide nodes keep the tree 3-4 levels deep for a million slots, so one batched find or set is
    a few dozen tensor ops rather than the ~130 of a binary tree (the ops, not the flops, cost).
    A min tree of the same shape beside it gives the smallest positive priority from its top K
    entries (RLlib's MinSegmentTree), where a scan of every leaf took ~9 % of an Oracle update.
    """
    K = 64

    def __init__(self, n, device):
        sizes = [-(-n // self.K) * self.K]                   # each level padded to whole nodes
        while sizes[-1] > self.K:
            sizes.append(-(-sizes[-1] // self.K ** 2) * self.K)
        self.n = n
        self.tree = torch.zeros(sum(sizes), dtype=torch.float64, device=device)
        self.levels = list(torch.split(self.tree, sizes))   # leaves first; views into one tensor
        self.min_tree = torch.full((sum(sizes),), torch.inf, dtype=torch.float64, device=device)
        self.mins = list(torch.split(self.min_tree, sizes))  # the same shape; 0 (empty) counts as inf

    def total(self):
        return self.levels[-1].cumsum(0)[-1]

    def min_positive(self):
        """The smallest priority of a sampleable slot (retired and empty slots hold 0)."""
        return self.mins[-1].min()

    def leaves(self, idx):
        return self.levels[0][idx]

    def set(self, idx, value):
        idx, value = _last_of_each(idx, value)
        self.levels[0][idx] = value
        self.mins[0][idx] = torch.where(value > 0, value, torch.inf)
        for i in range(1, len(self.levels)):
            idx = idx // self.K
            self.levels[i][idx] = self.levels[i - 1].view(-1, self.K)[idx].cumsum(1)[:, -1]
            self.mins[i][idx] = self.mins[i - 1].view(-1, self.K)[idx].amin(1)

    def find(self, u):
        """The leaf where the running sum of priorities passes u, never a zero-priority leaf."""
        i = torch.zeros_like(u, dtype=torch.long)
        for level in reversed(self.levels):
            c = F.pad(level.view(-1, self.K)[i].cumsum(1), (1, 0))         # (B, K + 1), c[:, 0] = 0
            u = torch.minimum(u, torch.nextafter(c[:, -1], c[:, 0]))       # below the node's sum, whatever the rounding
            pick = torch.searchsorted(c, u[:, None], right=True) - 1       # c[pick] <= u < c[pick + 1]
            u = u - c.gather(1, pick)[:, 0]
            i = i * self.K + pick[:, 0]
        return i

    def state_dict(self):
        return self.levels[0][:self.n].cpu().clone()

    def load_state_dict(self, leaves):
        if leaves.shape != (self.n,):
            raise DmapError(f"the checkpoint's priority tree has shape {tuple(leaves.shape)}, not ({self.n},): "
                            f"it comes from an older replay layout; rerun with --force to retrain")
        self.set(torch.arange(self.n, device=self.tree.device), leaves.to(self.tree.device))


def memory_bytes(device):
    """The device's memory in bytes (the machine's RAM for the CPU); None where it can't be read."""
    try:
        if device.type == "cuda":
            return torch.cuda.get_device_properties(device).total_memory
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError, RuntimeError):
        return None


class Replay:
    """Each transition stored once, one stream per env worker; H(t) gathered by index.

    Slot j of stream e holds the pair (s_j, a_j), r_j, s'_j, done_j (terminated; with
    time_limit terminal also at the time limit), the body p_j and k_j, the steps since its
    episode began. H at j is the pairs j-T..j-1 of that stream, zero
    where the distance exceeds k_j (before the episode began); H at j+1 is the pairs j-T+1..j.
    A slot is sampled only while the T slots before it still hold its history.
    """

    def __init__(self, env_name, n_envs, capacity, prioritized, device="cpu", per_weights="buffer"):
        n_s, n_a, n_p = ENV[env_name].dims
        self.per_weights = check_choice("per_weights", per_weights, SAC_CHOICES["per_weights"])
        self.n_s, self.n_envs, self.cap, self.device = n_s, n_envs, capacity // n_envs, torch.device(device)
        if self.cap <= 2 * T:
            raise DmapError(f"--buffer-size {capacity} is too small for {n_envs} envs (--num-envs): give at least "
                            f"{(2 * T + 1) * n_envs}")
        shapes = {"pair": (n_s + n_a,), "next_state": (n_s,), "reward": (), "terminated": (),
                  "morphology": (n_p,), "k": ()}
        need = n_envs * self.cap * (4 * sum(math.prod(v) for v in shapes.values()) + (16 if prioritized else 0))
        if need > (have := memory_bytes(self.device) or math.inf):   # torch's own error names no flag
            raise DmapError(f"--buffer-size {capacity} needs {need / 2**30:.1f} GiB of replay, more than the "
                            f"{have / 2**30:.1f} GiB of this {self.device.type}")
        self.data = {key: torch.zeros((n_envs, self.cap) + shape, device=self.device,
                                      dtype=torch.int32 if key == "k" else torch.float32)
                     for key, shape in shapes.items()}
        self.n = 0  # transitions written per stream (the streams advance in lockstep)
        self.tree = SumTree(n_envs * self.cap, self.device) if prioritized else None
        self.max_priority = 1.0
        self._pending = {}  # (stream, slot) -> priority, not yet in the tree

    def nbytes(self):
        tree = 0 if self.tree is None else (self.tree.tree.numel() + self.tree.min_tree.numel()) * 8
        return sum(v.numel() * v.element_size() for v in self.data.values()) + tree

    def add(self, state, action, reward, next_state, terminated, morphology, k):
        """One step of every env stream (arrays with a leading n_envs axis)."""
        slot = self.n % self.cap
        rows = {"pair": np.concatenate([state, action], 1), "next_state": next_state, "reward": reward,
                "terminated": terminated, "morphology": morphology, "k": k}
        for key, value in rows.items():
            self.data[key][:, slot] = torch.as_tensor(np.asarray(value), device=self.device).to(self.data[key].dtype)
        if self.tree is not None:   # priorities go into the tree in one batch, before the next sample
            retired = self.n - self.cap + T          # its history is about to be overwritten
            self._pending.update({(e, slot): self.max_priority for e in range(self.n_envs)})
            if retired >= 0:
                self._pending.update({(e, retired % self.cap): 0.0 for e in range(self.n_envs)})
        self.n += 1

    def _flush(self):
        """Write the priorities of the slots added since the last sample (the last value per slot)."""
        if self.tree is not None and self._pending:
            slots = torch.tensor([e * self.cap + j for e, j in self._pending], device=self.device)
            self.tree.set(slots, torch.tensor(list(self._pending.values()), dtype=torch.float64, device=self.device))
            self._pending = {}

    def sample(self, batch_size, history=True):
        """(slots, batch, importance weights or None); uses torch's global RNG on the device."""
        self._flush()
        lo = max(0, self.n - self.cap + T)
        if self.tree is None:
            j = torch.randint(lo, self.n, (batch_size,), device=self.device) % self.cap
            e = torch.randint(self.n_envs, (batch_size,), device=self.device)
            slots, weights = e * self.cap + j, None
        else:
            total = self.tree.total()
            slots = self.tree.find(torch.rand(batch_size, dtype=torch.float64, device=self.device) * total)
            n = self.n_envs * (self.n - lo)
            weights = (n * self.tree.leaves(slots) / total) ** -PER_BETA
            # RLlib divides by the largest weight a stored slot could get (from the smallest
            # priority), so a batch of only high-priority slots keeps weights below 1
            largest = (n * self.tree.min_positive() / total) ** -PER_BETA if self.per_weights == "buffer" \
                else weights.max()
            weights = (weights / largest).float()
        return slots, self.gather(slots, history), weights

    def gather(self, slots, history=True):
        """The SAC batch (section 6) at these slots; without `history` (Simple, Oracle) only the
        previous pair is gathered, 2 pairs instead of T + 1 = 31."""
        e, j = slots // self.cap, slots % self.cap
        back = T if history else 1
        d = torch.arange(back, -1, -1, device=self.device)                    # back..0 steps back
        valid = d <= self.data["k"][e, j, None]                                 # (B, back + 1)
        pairs = self.data["pair"][e[:, None], (j[:, None] - d) % self.cap]      # (B, back + 1, C)
        pairs = torch.where(valid[..., None], pairs, 0.0)
        n_s, p = self.n_s, self.data["morphology"][e, j]
        action = pairs[:, -1, n_s:]
        obs = {"state": pairs[:, -1, :n_s], "prev_action": pairs[:, -2, n_s:], "morphology": p}
        next_obs = {"state": self.data["next_state"][e, j], "prev_action": action, "morphology": p}
        if history:
            obs["history"], next_obs["history"] = pairs[:, :T].transpose(1, 2), pairs[:, 1:].transpose(1, 2)
        return {"obs": obs, "next_obs": next_obs, "action": action,
                "reward": self.data["reward"][e, j], "done": self.data["terminated"][e, j]}

    def update_priorities(self, slots, td):
        priority = (td.double() + PER_EPS) ** PER_ALPHA
        self.tree.set(slots, priority)
        self.max_priority = max(self.max_priority, float(priority.max()))

    def state_dict(self):
        self._flush()
        filled = min(self.n, self.cap)
        return {"n": self.n, "max_priority": self.max_priority,
                "data": {k: v[:, :filled].cpu().clone() for k, v in self.data.items()},
                "tree": None if self.tree is None else self.tree.state_dict()}

    def load_state_dict(self, state):
        self.n, self.max_priority = state["n"], state["max_priority"]
        for key, value in state["data"].items():
            self.data[key][:, :value.shape[1]] = value.to(self.device)
        if self.tree is not None:
            self.tree.load_state_dict(state["tree"])


# --- Env workers ------------------------------------------------------------------------------

# The process-wide settings, made once by init_process() at the start of a CLI command, a test
# session or a Ray task; nothing happens at import.
PROCESS = {"malloc_tuned": False, "env_worker_start": "fork"}


def keep_freed_memory():
    """Make glibc's malloc keep freed memory for reuse instead of handing it back to the kernel.

    An update allocates MB-sized temporaries (TCN's per-step MLP over B x T rows, DMAP's conv
    over C x B rows). With glibc's defaults, depending on the heap's layout, many of them go back
    to the kernel (unmapped, or trimmed off the heap) and every page faults in again next time:
    7-10 M minor faults in 2000 hopper DMAP updates, ~15 % of a training run (bench --what
    update prints the ratio). 32 MiB is glibc's largest mmap threshold.
    DMAP_MALLOC_DEFAULTS=1 keeps glibc's defaults (the bench's baseline).
    """
    import ctypes
    import platform
    if platform.libc_ver()[0] != "glibc" or os.environ.get("DMAP_MALLOC_DEFAULTS") == "1":
        return False
    libc = ctypes.CDLL(None)
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 32 << 20) and libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))


def init_process(env_worker_start="fork"):
    """Tune malloc for the update's temporaries (keep_freed_memory) and say how env workers
    start: fork is instant; a Ray task (a threaded process) needs "forkserver"."""
    PROCESS.update(malloc_tuned=keep_freed_memory(), env_worker_start=env_worker_start)
    if env_worker_start == "forkserver":   # the server imports this file once; each env worker forks from it
        import multiprocessing
        multiprocessing.get_context("forkserver").set_forkserver_preload([__name__])
    return PROCESS


def _die_with_parent():
    """A worker process (env or eval): Ctrl-C or SIGTERM to the process group is the parent's to
    handle (it checkpoints and closes us); if the parent dies (SIGKILL), Linux kills us with it,
    at once and silently, instead of our failing on its broken pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if sys.platform == "linux":
        import ctypes
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def _worker_env(env_name, sigma, max_episode_steps, trainer_pid):
    """Runs in each env worker process, and once in the trainer itself: AsyncVectorEnv builds a
    dummy env there for its spaces, and the trainer must keep its signals and its own life."""
    if os.getpid() != trainer_pid:
        _die_with_parent()
    return make_env(env_name, sigma, max_episode_steps=max_episode_steps)


class Rollout:
    """n_envs envs stepping in worker processes; tracks each stream's body, k and return.
    time_limit="terminal" stores a time-limit end as terminal (RLlib's way), else as truncated."""

    def __init__(self, env_name, sigma, n_envs, seed, max_episode_steps=MAX_EPISODE_STEPS, time_limit="bootstrap"):
        self.limit_is_terminal = check_choice("time_limit", time_limit, SAC_CHOICES["time_limit"]) == "terminal"
        fns = [functools.partial(_worker_env, env_name, sigma, max_episode_steps, os.getpid())] * n_envs
        self.envs = gym.vector.AsyncVectorEnv(fns, context=PROCESS["env_worker_start"],
                                              autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        self.obs, info = self.envs.reset(seed=seed)
        self.morphology = info["morphology"].astype(np.float32)
        self.k = np.zeros(n_envs, np.int32)
        self.ep_return = np.zeros(n_envs)

    def obs_tensors(self, device):
        obs = dict(self.obs, morphology=self.morphology)
        return {key: torch.as_tensor(value, device=device) for key, value in obs.items()}

    def step(self, action, replay, work=None):
        """Step every env with `action` while `work()` runs here; store the transitions and return
        the finished episodes as (return, forward speed m/s) pairs."""
        self.envs.step_async(action)
        if work is not None:
            work()
        obs, reward, terminated, truncated, info = self.envs.step_wait()
        ended = terminated | truncated
        next_state = obs["state"].copy()
        if ended.any():
            next_state[ended] = np.stack([o["state"] for o in info["final_obs"][ended]])
        done = ended if self.limit_is_terminal else terminated
        replay.add(self.obs["state"], action, reward, next_state, done, self.morphology, self.k)
        self.ep_return += reward
        speed = info["final_info"]["speed"][ended] if ended.any() else []
        finished = list(zip(self.ep_return[ended].tolist(), np.asarray(speed, float).tolist()))
        self.ep_return[ended], self.k = 0.0, np.where(ended, 0, self.k + 1).astype(np.int32)
        self.obs, self.morphology = obs, info["morphology"].astype(np.float32)
        return finished

    def close(self):
        self.envs.close()


# =============================================================================================
# 5. Networks
# Owns every actor and critic (paper §3, Appendix table "Parameters of SAC"), each arch's nets
# (ARCH_NETS) and the encoders' precision and conv; uses sections 1 and 3, and torch.
# =============================================================================================
# Shapes: B batch, C = N_S + N_A history channels, T steps, G a group (joints, twin critics).

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
N_Z = 4          # morphology encoding size (Oracle, TCN, RMA)
N_V = 4          # DMAP value encoding size
CONV = ((5, 4), (3, 1), (3, 1))  # (kernel, stride) per TCN layer: 30 -> 7 -> 5 -> 3
CONV_FILTERS = 32


@functools.cache
def native_bf16(device_type="cpu"):
    """Whether this machine runs bf16 natively: AMX or AVX512-BF16 on the CPU (Linux's cpuinfo
    flags), or a CUDA GPU with bf16. Elsewhere bf16 is emulated and slower than fp32."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


def default_precision(arch, device_type="cpu"):
    """bf16 for the archs whose bf16 encoder the bench measured faster, where the hardware has
    native bf16; fp32 elsewhere."""
    return "bf16" if ARCH[arch].bf16 and native_bf16(device_type) else "fp32"


def default_conv(arch, device_type="cpu"):
    """The conv setting a new cell of `arch` gets on this machine: a rule on the CPU's flags only
    (never a timing), so the same command on the same machine trains the same numbers. Banded
    GEMMs for the archs whose record says so (DMAP's one-channel rows: `bench --what update`
    measured them faster on a CPU without native bf16, AMD EPYC with AVX2 only; the README has the
    numbers). Where bf16 is native, fp32 cells are rare and the Conv1d stays."""
    fast = ARCH[arch].banded and device_type == "cpu" and not native_bf16(device_type)
    return "banded" if fast else "conv1d"


BF16_MIN_BATCH = 64


def precision_reason(arch, precision, device_type):
    """Why a run has this precision, for its log line."""
    if not ARCH[arch].encoder:
        return "no history encoder to run in bf16"
    native = native_bf16(device_type)
    if precision == "bf16":
        return "native bf16 on this " + device_type if native else "asked for, but emulated on this " + device_type
    return ("asked for, or as the run it resumes started" if native
            else f"this {device_type} has no native bf16 (AMX, AVX512-BF16 or CUDA)")


# The fp32 banded conv (conv "banded") beats the Conv1d from ~32 samples (DMAP, AMD EPYC AVX2:
# 1.04x hopper, 1.19x ant at 32; 0.69x, 0.73x at 2; bench --what update), so acting's one sample
# per env worker keeps the Conv1d, while the update (256) and evaluation (EVAL_BATCH) run banded.
BANDED_MIN_BATCH = 32


def in_banded(conv, history):
    """Whether a history encoder runs this fp32 batch's conv stack as banded GEMMs."""
    return conv == "banded" and history.shape[0] >= BANDED_MIN_BATCH


# bf16 pays off on the update's batches (256 samples: thousands of encoder rows); on the few
# samples of acting (one per env worker) its casts cost more than it saves (DMAP at 2 samples:
# 1.24 ms vs 0.72 ms fp32), so smaller batches, acting and eval (EVAL_BATCH) included, run fp32.
def in_bf16(precision, history):
    """Whether a history encoder runs this batch in bf16."""
    return precision == "bf16" and history.shape[0] >= BF16_MIN_BATCH


def encoder_precision(bf16, device_type):
    """bf16 autocast for a history encoder: its matmuls and convs in bf16, while the weights, Adam
    and the losses stay fp32; its output is cast back to fp32. Not bf16: nothing changes."""
    return torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16)


def mlp(sizes, out_act=None, layer=nn.Linear):
    """Layers `layer(a, b)` between consecutive sizes, ReLU between them, out_act at the end."""
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(layer(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU(inplace=True))  # same values, one tensor less per layer
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class GroupLinear(nn.Module):
    """G independent linear layers run as one bmm: x (G, B, in) -> (G, B, out)."""

    def __init__(self, groups, n_in, n_out):
        super().__init__()
        bound = 1.0 / math.sqrt(n_in)  # nn.Linear's default init, per group
        self.weight = nn.Parameter(torch.empty(groups, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, 1, n_out).uniform_(-bound, bound))

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)


def group_mlp(groups, sizes):
    """G independent MLPs of the same sizes, each layer one bmm over the group."""
    return mlp(sizes, layer=lambda a, b: GroupLinear(groups, a, b))


def band_index(c_in, l_in, c_out, k, stride):
    """Where each weight of a Conv1d (c_out, c_in, k) sits in the equivalent dense matrix
    (c_out * l_out, c_in * l_in), laid out as nn.Linear's weight: its flat index into the
    weights, or the extra zero slot."""
    l_out = (l_in - k) // stride + 1
    index = torch.full((c_out * l_out, c_in * l_in), c_out * c_in * k, dtype=torch.long)
    co, ci, kk, lo = torch.meshgrid(*map(torch.arange, (c_out, c_in, k, l_out)), indexing="ij")
    index[co * l_out + lo, ci * l_in + lo * stride + kk] = (co * c_in + ci) * k + kk
    return index


def _fused_linear_relu_available():
    try:
        return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    except (AttributeError, RuntimeError):
        return False


FUSED_LINEAR_RELU = _fused_linear_relu_available()


class _LinearReLU(torch.autograd.Function):
    """relu(x W^T + b) as one oneDNN kernel, the ReLU applied to the GEMM's output in place.

    In bf16 it is 2-3x faster than addmm then relu_ at the encoders' shapes (thousands of rows,
    tens to hundreds of columns), where the separate ReLU is a pass over memory as long as the
    GEMM. Backward: the ReLU's mask, then the two GEMMs (the same maths as autograd's)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        y = torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu", [], "")
        ctx.save_for_backward(x, weight, y)
        return y

    @staticmethod
    def backward(ctx, grad):
        x, weight, y = ctx.saved_tensors
        grad = torch.ops.aten.threshold_backward(grad, y, 0)
        return (grad @ weight if ctx.needs_input_grad[0] else None), grad.T @ x, grad.sum(0)


def linear_relu(x, weight, bias):
    """relu(x W^T + b) in x's dtype: x (N, in), weight (out, in), bias (out,), the fp32 master
    weights cast here (their gradients flow back as fp32)."""
    weight, bias = weight.to(x.dtype), bias.to(x.dtype)
    if x.device.type == "cpu" and FUSED_LINEAR_RELU and (x.dtype != torch.bfloat16 or native_bf16()):
        return _LinearReLU.apply(x, weight, bias)
    return F.relu(F.linear(x, weight, bias))


def relu_mlp(seq, x, bf16):
    """An mlp(..., nn.ReLU) (Linear, ReLU, ..., Linear, ReLU) on x (..., in): in bf16 each layer
    one fused linear_relu over the flattened rows; else the module itself, as in fp32 cells."""
    if not bf16:
        return seq(x)
    lead, x = x.shape[:-1], x.reshape(-1, x.shape[-1]).to(torch.bfloat16)
    for linear in seq[::2]:
        x = linear_relu(x, linear.weight, linear.bias)
    return x.reshape(*lead, -1)


def conv_out_len(length):
    for k, stride in CONV:
        length = (length - k) // stride + 1
    return length


class TemporalConv(nn.Module):
    """The TCN stack: Conv1d with 32 filters, k [5, 3, 3], s [4, 1, 1], no padding, ReLU.

    x (N, c_in, T) -> (N, 32 * 3). `banded=True` runs each layer as one dense GEMM + ReLU
    (linear_relu) whose banded matrix is scattered from the same Conv1d weights every forward
    (`as_gemms`), in bf16 under autocast, else in fp32; the parameters, and so every checkpoint,
    are the Conv1d's either way. The caller decides per batch (DMAP under bf16: always, as AMX runs
    the GEMM ~3x faster than the bf16 conv at its C x B rows of one channel; in fp32: in_banded).
    A stack built with `gemms=False` has no band buffers and runs only the Conv1d.
    """

    def __init__(self, c_in, gemms=True):
        super().__init__()
        layers, length = [], T
        for i, (k, stride) in enumerate(CONV):
            layers += [nn.Conv1d(c_in, CONV_FILTERS, k, stride), nn.ReLU(inplace=True)]
            if gemms:
                self.register_buffer(f"band{i}", band_index(c_in, length, CONV_FILTERS, k, stride),
                                     persistent=False)
            c_in, length = CONV_FILTERS, (length - k) // stride + 1
        self.net = nn.Sequential(*layers, nn.Flatten())
        self.out_len = conv_out_len(T)

    def forward(self, x, banded=False):
        if not banded:
            return self.net(x)
        return self.as_gemms(x.to(torch.bfloat16) if torch.is_autocast_enabled(x.device.type) else x)

    def as_gemms(self, x):
        """The same stack in x's dtype, each layer relu(x (N, c_in * l_in) @ W^T + b), W
        (c_out * l_out, c_in * l_in) banded."""
        x = x.flatten(1)
        for i, conv in enumerate(self.net[:-1:2]):
            w = torch.cat([conv.weight.flatten(), conv.weight.new_zeros(1)])[getattr(self, f"band{i}")]
            x = linear_relu(x, w, conv.bias.repeat_interleave(w.shape[0] // CONV_FILTERS))
        return x


def squash_head(out, n_a):
    """(..., 2 n_a) -> mean, clamped log-std."""
    mean, log_std = out[..., :n_a], out[..., n_a:]
    return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


def encoded_policy(policy, n_a, obs, z):
    """The MLP policy of Oracle, TCN and RMA on (s_t, a_{t-1}, z) -> mean, log-std."""
    return squash_head(policy(torch.cat([obs["state"], obs["prev_action"], z], -1)), n_a)


class SimpleActor(nn.Module):
    inputs = ("state",)

    def __init__(self, n_s, n_a, n_p):
        super().__init__()
        self.n_a = n_a
        self.net = mlp([n_s, 256, 256, 2 * n_a])

    def forward(self, obs):
        return (*squash_head(self.net(obs["state"]), self.n_a), {})


class OracleActor(nn.Module):
    """Morphology encoder z = tanh(MLP[256, 128](p)) -> 4, policy MLP[128, 128] on (s, a_prev, z)."""
    inputs = ("state", "prev_action", "morphology")

    def __init__(self, n_s, n_a, n_p):
        super().__init__()
        self.n_a = n_a
        self.encoder = mlp([n_p, 256, 128, N_Z], nn.Tanh())
        self.policy = mlp([n_s + n_a + N_Z, 128, 128, 2 * n_a])

    def act_from(self, obs, z):
        return encoded_policy(self.policy, self.n_a, obs, z)

    def forward(self, obs):
        z = self.encoder(obs["morphology"])
        return (*self.act_from(obs, z), {"z": z})


class TCNEncoder(nn.Module):
    """Per-step MLP[128, 32] on (s, a), the temporal conv stack, then a linear map to 4."""

    def __init__(self, n_s, n_a, precision="fp32", conv="conv1d"):
        super().__init__()
        self.precision = check_choice("precision", precision, PRECISIONS)
        self.conv_impl = check_choice("conv", conv, CONVS)
        self.step = mlp([n_s + n_a, 128, CONV_FILTERS], nn.ReLU(inplace=True))
        # 32 channels x B rows: the bf16 Conv1d beats the GEMM, and so does the fp32 one (bench)
        self.conv = TemporalConv(CONV_FILTERS, gemms=conv == "banded")
        self.out = nn.Linear(CONV_FILTERS * self.conv.out_len, N_Z)

    def forward(self, history):                              # (B, C, T)
        bf16 = in_bf16(self.precision, history)
        banded = not bf16 and in_banded(self.conv_impl, history)
        with encoder_precision(bf16, history.device.type):   # the per-step MLP over B x T rows
            z = self.out(self.conv(relu_mlp(self.step, history.transpose(1, 2), bf16).transpose(1, 2), banded))
        return z.float()


class TCNActor(nn.Module):
    inputs = ("state", "prev_action", "history")

    def __init__(self, n_s, n_a, n_p, precision="fp32", conv="conv1d"):
        super().__init__()
        self.n_a = n_a
        self.encoder = TCNEncoder(n_s, n_a, precision, conv)
        self.policy = mlp([n_s + n_a + N_Z, 128, 128, 2 * n_a])

    def forward(self, obs):
        z = self.encoder(obs["history"])
        return (*encoded_policy(self.policy, self.n_a, obs, z), {"z": z})


class RMAActor(nn.Module):
    """RMA phase 2: a TCN adaptation module estimates z from H(t); the Oracle policy is frozen."""
    inputs = ("state", "prev_action", "history")

    def __init__(self, n_s, n_a, n_p, precision="fp32", conv="conv1d"):
        super().__init__()
        self.oracle = OracleActor(n_s, n_a, n_p)
        self.adapter = TCNEncoder(n_s, n_a, precision, conv)
        self.oracle.requires_grad_(False)

    def forward(self, obs):
        z = self.adapter(obs["history"])
        return (*self.oracle.act_from(obs, z), {"z": z})


class DMAPActor(nn.Module):
    """DMAP (paper §3): per-channel TCN -> keys and values, attention over channels, N_A controllers.

    Each of the C history rows runs through the same single-input-channel conv stack and
    MLP[128, 32]; k_i in R^{N_A}, v_i in R^{N_V}. K = softmax over the C channels of each column
    of K~, so joint j's attention sums to 1; e_j = K[:, j]^T V. Joint controller j, MLP[32, 32]
    on (s_t, a_{t-1}, e_j), gives (mean_j, log-std_j); the N_A controllers are one bmm.
    `ablate=True` is DMAP-ne: every e_j set to zero (test-time ablation, same weights).
    attention="released" is the authors' code instead of the formula: it reshapes K~ (B, C, N_A)
    and V (B, C, N_V) to (B, N_A, C) and (B, N_V, C) without a transpose, then takes the softmax
    over the last axis, so each joint attends to a scrambled block of (channel, joint) keys.
    """
    inputs = ("state", "prev_action", "history")

    def __init__(self, n_s, n_a, n_p, attention=DEFAULT_ATTENTION, precision="fp32", conv="conv1d"):
        super().__init__()
        self.n_a, self.released = n_a, check_choice("attention", attention, ATTENTIONS) == "released"
        self.precision = check_choice("precision", precision, PRECISIONS)
        self.conv_impl = check_choice("conv", conv, CONVS)
        self.conv = TemporalConv(1)
        self.features = mlp([CONV_FILTERS * self.conv.out_len, 128, 32], nn.ReLU(inplace=True))
        self.key = nn.Linear(32, n_a)
        self.value = nn.Linear(32, N_V)
        self.controllers = group_mlp(n_a, [n_s + n_a + N_V, 32, 32, 2])

    def attention(self, history):
        """K (B, C, N_A), columns summing to 1 over channels, and E = K^T V (B, N_A, N_V)."""
        b, c, t = history.shape
        bf16 = in_bf16(self.precision, history)
        banded = bf16 or in_banded(self.conv_impl, history)
        with encoder_precision(bf16, history.device.type):   # the softmax stays fp32
            f = relu_mlp(self.features, self.conv(history.reshape(b * c, 1, t), banded), bf16).reshape(b, c, -1)
            k, v = self.key(f).float(), self.value(f).float()
        if self.released:
            K = torch.softmax(k.reshape(b, self.n_a, c), dim=2).transpose(1, 2)
            v = v.reshape(b, N_V, c).transpose(1, 2)
        else:
            K = torch.softmax(k, dim=1)
        return K, K.transpose(1, 2) @ v

    def act_from(self, obs, E):
        """Joint controller j on (s_t, a_{t-1}, e_j), all N_A of them in one bmm."""
        sa = torch.cat([obs["state"], obs["prev_action"]], -1)              # (B, N_S + N_A)
        x = torch.cat([sa.unsqueeze(0).expand(self.n_a, -1, -1), E.transpose(0, 1)], -1)
        out = self.controllers(x)                                            # (N_A, B, 2)
        return out[..., 0].T, out[..., 1].T.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs, ablate=False):
        K, E = self.attention(obs["history"])
        if ablate:
            E = torch.zeros_like(E)
        return (*self.act_from(obs, E), {"K": K, "E": E})


class SimpleCritic(nn.Module):
    """Twin Q MLP[256, 256] on (s, a), both Qs in one bmm: -> (2, B)."""
    inputs = ("state",)

    def __init__(self, n_s, n_a, n_p):
        super().__init__()
        self.q = group_mlp(2, [n_s + n_a, 256, 256, 1])

    def forward(self, obs, action):
        x = torch.cat([obs["state"], action], -1)
        return self.q(x.unsqueeze(0).expand(2, -1, -1)).squeeze(-1)


class OracleCritic(nn.Module):
    """Twin oracle critics: z = tanh(MLP[256, 128](p)) -> 4, Q MLP[128, 128] on (s, a_prev, z, a)."""
    inputs = ("state", "prev_action", "morphology")

    def __init__(self, n_s, n_a, n_p):
        super().__init__()
        self.encoder = group_mlp(2, [n_p, 256, 128, N_Z])
        self.q = group_mlp(2, [n_s + n_a + N_Z + n_a, 128, 128, 1])

    def forward(self, obs, action):
        z = torch.tanh(self.encoder(obs["morphology"].unsqueeze(0).expand(2, -1, -1)))
        sa = torch.cat([obs["state"], obs["prev_action"]], -1).unsqueeze(0).expand(2, -1, -1)
        return self.q(torch.cat([sa, z, action.unsqueeze(0).expand(2, -1, -1)], -1)).squeeze(-1)


# arch -> (actor, critic). What each network reads is its `inputs`: only the Oracle actor and
# the oracle critic read the morphology. DMAP-ne is DMAP's actor with ablate=True.
ARCH_NETS = {"simple": (SimpleActor, SimpleCritic), "oracle": (OracleActor, OracleCritic),
             "tcn": (TCNActor, OracleCritic), "rma": (RMAActor, OracleCritic),
             "dmap": (DMAPActor, OracleCritic)}


def build_nets(arch, env_name, attention=DEFAULT_ATTENTION, precision="fp32", conv="conv1d"):
    """(actor, critic) of an arch; `attention` is DMAP's option (the formula or the released code),
    `precision` and `conv` those of the history encoder (the archs that have one)."""
    actor_cls, critic_cls = ARCH_NETS[check_choice("arch", arch, ARCH_NETS)]
    options = ({"attention": attention} if ARCH[arch].attention else {}) | \
        ({"precision": precision, "conv": conv} if ARCH[arch].encoder else {})
    return actor_cls(*ENV[env_name].dims, **options), critic_cls(*ENV[env_name].dims)


def n_params(module, trainable_only=False):
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


# =============================================================================================
# 6. Soft Actor-Critic
# Owns the SAC losses and one gradient update (the paper's Appendix, "Hyperparameters");
# uses sections 1, 3 and 5.
# =============================================================================================
# A batch is {"obs": {...}, "action", "reward", "done", "next_obs": {...}} of tensors.

def squashed_sample(mean, log_std):
    """a = tanh(u), u ~ N(mean, std), and log pi(a) with the tanh change of variables."""
    eps = torch.randn_like(mean)
    u = mean + log_std.exp() * eps
    log_prob = (-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)  # log(1 - tanh(u)^2)
    return torch.tanh(u), log_prob


def pick(obs, module):
    """The inputs a network declares, and nothing else (only Oracle nets see the morphology)."""
    return {k: obs[k] for k in module.inputs}


class SAC:
    """Actor, twin critic + target, log alpha and their Adam optimisers (one object to save); hp:
    sac_hparams() of a cell's config (section 7)."""

    def __init__(self, arch, env_name, hp, device="cpu", **net_options):
        self.hp, self.device = dict(hp), torch.device(device)
        self.actor, self.critic = (m.to(self.device) for m in build_nets(arch, env_name, **net_options))
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(hp["initial_alpha"]), device=self.device, requires_grad=True)
        self.target_entropy = -float(ENV[env_name].dims[1])
        trainable = [p for p in self.actor.parameters() if p.requires_grad]
        # fused: one kernel per step, not per tensor
        adam = functools.partial(torch.optim.Adam, lr=hp["lr"], eps=hp["adam_eps"], fused=True)
        self.actor_opt, self.critic_opt = adam(trainable), adam(self.critic.parameters())
        self.alpha_opt = adam([self.log_alpha])

    def state_dict(self):
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().cpu(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "alpha_opt": self.alpha_opt.state_dict()}

    def load_state_dict(self, state):
        for key in ("actor", "critic", "critic_target", "actor_opt", "critic_opt", "alpha_opt"):
            getattr(self, key).load_state_dict(state[key])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])

    def critic_loss(self, batch, weights=None):
        """Clipped double-Q TD loss, summed over the twins; returns it and |TD| per sample (the new
        PER priorities: the twins' mean or max)."""
        with torch.no_grad():
            mean, log_std, _ = self.actor(pick(batch["next_obs"], self.actor))
            next_action, next_logp = squashed_sample(mean, log_std)
            q_next = self.critic_target(pick(batch["next_obs"], self.critic), next_action).min(0).values
            target = batch["reward"] + self.hp["gamma"] * (1.0 - batch["done"]) * (
                q_next - self.log_alpha.exp() * next_logp)
        q = self.critic(pick(batch["obs"], self.critic), batch["action"])       # (2, B)
        td = q - target
        w = 1.0 if weights is None else weights
        if self.hp["critic_loss"] == "huber":
            per_sample = F.huber_loss(q, target.expand_as(q), reduction="none", delta=1.0)
        else:
            per_sample = td.pow(2)
        priority = td.abs().mean(0) if self.hp["per_priority"] == "mean" else td.abs().max(0).values
        return (w * per_sample).mean(1).sum(), priority.detach()

    def actor_alpha_loss(self, batch):
        mean, log_std, _ = self.actor(pick(batch["obs"], self.actor))
        action, logp = squashed_sample(mean, log_std)
        q = self.critic(pick(batch["obs"], self.critic), action).min(0).values
        actor_loss = (self.log_alpha.exp().detach() * logp - q).mean()
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        return actor_loss, alpha_loss

    def update(self, batch, weights=None):
        """One full SAC step: critic, actor (critic frozen), alpha, Polyak target update."""
        critic_loss, td = self.critic_loss(batch, weights)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.critic.requires_grad_(False)
        actor_loss, alpha_loss = self.actor_alpha_loss(batch)
        self.actor_opt.zero_grad(set_to_none=True)
        self.alpha_opt.zero_grad(set_to_none=True)
        (actor_loss + alpha_loss).backward()   # disjoint parameters: one backward serves both
        self.actor_opt.step()
        self.alpha_opt.step()
        self.critic.requires_grad_(True)
        with torch.no_grad():
            torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()),
                                 self.hp["tau"])
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach(),
                "alpha": self.log_alpha.detach().exp()}, td


# =============================================================================================
# 7. Cells and artifacts
# Owns the cell key, the artifact layout, a cell's training config and the rules of "done" (trained
# with this config, intact, evaluated on which test set and body count); uses sections 1-3 and 5.
# =============================================================================================

@dataclasses.dataclass(frozen=True)
class Cell:
    """One cached result: (env, arch, sigma, seed), validated, sigma a canonical float.

    Its files live in dir(root) = root/<env>/<arch>/sigma<σ>/seed<k>. A dmap-ne cell holds only
    eval files: its weights are those of its `source`, the dmap cell; an rma cell `needs` the
    Oracle cell of the same key (its phase 1)."""
    env: str
    arch: str
    sigma: float
    seed: int

    def __post_init__(self):
        check_env_name(self.env)
        check_choice("arch", self.arch, ARCHS)
        object.__setattr__(self, "sigma", check_sigma(self.sigma))
        if round(self.sigma, 3) != self.sigma:   # cells are named by σ: 0.30000000001 would be another cell
            raise DmapError(f"a cell's sigma has at most 3 decimals, got {self.sigma!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or not 0 <= self.seed <= MAX_SEED:
            raise DmapError(f"seed must be an integer in 0..{MAX_SEED}, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def label(self):
        return f"{self.env}/{self.arch}/sigma{self.sigma}/seed{self.seed}"

    @property
    def point(self):
        return Point(self.env, self.arch, self.sigma)

    @property
    def source(self):
        weights_of = ARCH[self.arch].weights_of
        return dataclasses.replace(self, arch=weights_of) if weights_of else self

    @property
    def needs(self):
        needs = ARCH[self.arch].needs
        return dataclasses.replace(self, arch=needs) if needs else None

    @property
    def trains(self):
        """The cells that filling this one trains, in order: the one it needs, then its weights'."""
        return tuple(c for c in (self.needs, self.source) if c is not None)


@dataclasses.dataclass(frozen=True)
class Point:
    """A grid point (env, arch, sigma): what a table's entry shows, over the cells of its seeds."""
    env: str
    arch: str
    sigma: float

    def seed(self, seed):
        return Cell(self.env, self.arch, self.sigma, seed)


# --- A cell's training config and its files -------------------------------------------------
def flag(name):
    """The command-line spelling of a config key, for error messages: env_steps -> --env-steps."""
    return "--" + name.replace("_", "-")


def check_positive(name, value, integer=True, at_most=None):
    """A positive finite number (an integer if asked), at most `at_most`: NaN and inf fail here,
    not hours later inside the optimiser."""
    if value is None or not math.isfinite(value) or value <= 0 or (integer and int(value) != value):
        raise DmapError(f"{flag(name)} must be a positive {'integer' if integer else 'finite number'}, got {value}")
    if at_most is not None and value > at_most:
        raise DmapError(f"{flag(name)} must be at most {at_most}, got {value}")
    return value


def check_trainable(arch):
    if arch not in TRAINABLE:
        weights_of = ARCH[arch].weights_of if arch in ARCH else None
        hint = f": it is a {ARCH[weights_of].label} cell evaluated by `python dmap.py ablate`" if weights_of else ""
        raise DmapError(f"arch {arch!r} cannot be trained{hint}; choose from {', '.join(TRAINABLE)}")
    return arch


def budget(profile, env_name):
    """A profile's budget (PROFILES) for one body, with the body's own env steps where it needs
    more to leave the standing phase (EnvSpec.env_steps)."""
    steps = ENV[env_name].env_steps.get(profile)
    return PROFILES[profile] | ({"env_steps": steps} if steps else {})


def _option(help, type=None, choices=None, default=None):
    """A TrainConfig field that `train` exposes as --<name> (the flag's None: the field's default,
    or the profile's, body's or machine's where the default is None)."""
    return dataclasses.field(default=default, metadata={"help": help, "type": type, "choices": choices})


def applies(key, arch):
    """Whether a TrainConfig field is part of an arch's config (attention: DMAP's K; conv: the
    history encoders; rma_: phase 2)."""
    spec = ARCH[arch]
    return spec.phase2 if key.startswith("rma_") else spec.attention if key == "attention" else \
        spec.encoder if key == "conv" else True


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a cell's result, validated on construction.

    A field's default is its value, as the paper and the authors' code give it; a default of None
    is set per cell by for_cell(), which merges, later winning, the body (replay, PER), the
    profile (PROFILES, EnvSpec.env_steps), the machine (precision, conv) and the flags. A field
    that does not apply to the arch (applies()) is left out of config.json (as_dict()). The
    fields made with _option() are the `train` command's options."""
    # the cell and its budget profile
    env: str
    arch: str
    sigma: float
    seed: int
    profile: str
    # budget, per profile (PROFILES): an update costs ~100 env steps, so budgets spend env steps freely
    env_steps: int = _option("Override the profile's env steps.", int)
    utd: float = _option("Gradient updates per env step.", float)
    learning_starts: int = _option("Uniform random env steps before learning.", int)
    num_envs: int = _option("Env worker processes.", int)
    log_every: int = _option("Env steps between curve.csv rows.", int)
    checkpoint_every: int = _option(f"Env steps between checkpoints (SAC runs: and every {CHECKPOINT_WALL_S // 60} "
                                    "min of wall time).", int)
    # replay, per body (EnvSpec): prioritised for all but ant
    buffer_size: int = _option("Replay capacity (transitions).", int)
    prioritized: bool = None
    # the paper's SAC (its Appendix, "Hyperparameters")
    gamma: float = 0.995
    batch_size: int = 256
    lr: float = 3e-4
    tau: float = 0.005
    initial_alpha: float = 1.0
    # where the paper is silent: the authors' RLlib 1.6 SAC (sac_torch_policy)
    critic_loss: str = _option("Default: huber (RLlib; delta 1, a mean per critic), or mse.",
                               choices=SAC_CHOICES["critic_loss"], default="huber")
    per_priority: str = _option("PER priority from the twins' |TD|: their mean (default, RLlib) or the larger.",
                                choices=SAC_CHOICES["per_priority"], default="mean")
    per_weights: str = _option("Importance weights normalised by the buffer's or the batch's largest. "
                               "Default: buffer (RLlib).", choices=SAC_CHOICES["per_weights"], default="buffer")
    adam_eps: float = _option("Default: 1e-7 (RLlib).", float, default=1e-7)
    # our one deviation: RLlib (no_done_at_end false) ends the bootstrap at the 1000-step limit;
    # "bootstrap" treats the limit as the truncation it is
    time_limit: str = _option("Bootstrap at the 1000-step limit (default) or treat it as terminal (RLlib).",
                              choices=SAC_CHOICES["time_limit"], default="bootstrap")
    # networks and precision (precision and conv: per machine, HOW_IT_RUNS)
    attention: str = _option(f"{'/'.join(archs_with('attention'))} only: the paper's formula (default) "
                             "or the authors' released computation.",
                             choices=ATTENTIONS, default=DEFAULT_ATTENTION)
    precision: str = _option(f"Of the history encoders ({', '.join(archs_with('bf16'))}; batches of "
                             f"{BF16_MIN_BATCH} or more). Default: bf16 where "
                             "the hardware has it natively (AMX, AVX512-BF16, CUDA), else fp32; a stopped run "
                             "goes on as it started unless this is given.", choices=PRECISIONS)
    conv: str = _option(f"How the history encoder's fp32 conv stack runs ({', '.join(ENCODER_ARCHS)}). Default: "
                        f"banded GEMMs for {', '.join(archs_with('banded'))} on a CPU without native "
                        "bf16, else conv1d (Conv1d).", choices=CONVS)
    # RMA phase 2 (paper: "The morphology encoding can be regressed from experience"; the authors'
    # code): rounds x episodes gathered by the student, epochs over the growing set
    rma_lr: float = 1e-3
    rma_batch_size: int = 32
    rma_rounds: int = 10
    rma_episodes: int = 20
    rma_epochs: int = 10
    rma_max_steps: int = 1000

    @classmethod
    def for_cell(cls, cell, profile=DEFAULT_PROFILE, device="cpu", **overrides):
        """The config of a cell at a profile; None overrides are ignored. `device` (the one the
        run trains on) decides the default precision."""
        check_trainable(cell.arch)
        check_choice("profile", profile, PROFILES)
        env = ENV[cell.env]
        values = {"buffer_size": env.replay_size, "prioritized": env.prioritized, **budget(profile, cell.env),
                  **({"conv": default_conv(cell.arch, device)} if applies("conv", cell.arch) else {}),
                  "precision": default_precision(cell.arch, device)}
        given = {k: v for k, v in overrides.items() if v is not None}
        if given.get("batch_size", cls.batch_size) < BF16_MIN_BATCH:
            values["precision"] = "fp32"   # bf16 would not apply to these batches
        settable = {f.name for f in dataclasses.fields(cls)} - {f.name for f in dataclasses.fields(Cell)} - {"profile"}
        unknown = {k for k in given if k not in settable or not applies(k, cell.arch)}
        if unknown:
            only = {frozenset({"attention"}): f" (attention applies to {', '.join(archs_with('attention'))} only)",
                    frozenset({"conv"}): f" (conv applies to {', '.join(ENCODER_ARCHS)} only)"
                    }.get(frozenset(unknown), "")
            raise DmapError(f"unknown config keys {sorted(unknown)}{only}")
        return cls(**dataclasses.asdict(cell), profile=profile, **values | given)

    def __post_init__(self):
        Cell(self.env, self.arch, self.sigma, self.seed)
        for key in ("env_steps", "buffer_size", "batch_size", "log_every", "checkpoint_every"):
            check_positive(key, getattr(self, key))
        check_positive("num_envs", self.num_envs, at_most=MAX_NUM_ENVS)
        for key in ("utd", "lr", "tau", "adam_eps"):
            check_positive(key, getattr(self, key), integer=False)
        if self.env_steps % self.num_envs:
            raise DmapError(f"--env-steps {self.env_steps} must be a multiple of --num-envs {self.num_envs} "
                            "(each step advances every env worker)")
        if not 0 <= self.learning_starts < self.env_steps:
            raise DmapError(f"--learning-starts must be in 0..{self.env_steps - 1} (below --env-steps: "
                            f"random steps before the first update), got {self.learning_starts}")
        for key, allowed in (SAC_CHOICES | {"attention": ATTENTIONS, "precision": PRECISIONS, "conv": CONVS}).items():
            if getattr(self, key) is not None:
                check_choice(key, getattr(self, key), allowed)
        if self.precision == "bf16" and not ARCH[self.arch].bf16:
            why = (f"RMA phase 2 fits its adapter on batches of {self.rma_batch_size}, below bf16's {BF16_MIN_BATCH}"
                   if ARCH[self.arch].phase2 else "it has no history encoder")
            raise DmapError(f"--precision bf16 applies to {' and '.join(archs_with('bf16'))}, "
                            f"not {self.arch}: {why}")
        if self.precision == "bf16" and self.batch_size < BF16_MIN_BATCH:
            raise DmapError(f"--precision bf16 runs batches of at least {BF16_MIN_BATCH} in bf16; batch_size "
                            f"{self.batch_size} would run fp32 while the config said bf16: use --precision fp32")

    @property
    def cell(self):
        return Cell(self.env, self.arch, self.sigma, self.seed)

    def as_dict(self):
        """config.json: the keys that apply to this arch."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None and applies(k, self.arch)}

    @classmethod
    def options(cls):
        """The click options of `train`, one per _option() field."""
        out = []
        for f in dataclasses.fields(cls):
            if f.metadata.get("help"):
                kind = click.Choice(f.metadata["choices"]) if f.metadata["choices"] else f.metadata["type"]
                out.append(click.option(flag(f.name), type=kind, help=f.metadata["help"]))
        return out


SAC_KEYS = ("gamma", "batch_size", "lr", "tau", "initial_alpha", "critic_loss", "per_priority", "per_weights",
            "adam_eps", "time_limit")


def sac_hparams(cfg=TrainConfig):
    """SAC's hyperparameters of a cell's config, or TrainConfig's defaults (benchmarks, tests)."""
    return {k: getattr(cfg, k) for k in SAC_KEYS}


CONFIG_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,)}


def check_config_types(path, config):
    """A stored config whose value has the wrong JSON type ("600" for 600) is a broken cell, not a
    missing one (its comparison with any config would fail, and so would its advice)."""
    for f in dataclasses.fields(TrainConfig):
        value = config.get(f.name)
        if value is not None and (not isinstance(value, CONFIG_TYPES[f.type])
                                  or (isinstance(value, bool) and f.type != "bool")):
            raise DmapError(f"{path}: {f.name} is {value!r}, not a JSON {f.type}: retrain the cell with --force")


def net_options(cfg):
    """What build_nets needs of a cell's config (a stored dict; cells from before these keys: the defaults)."""
    return {key: cfg.get(key, LEGACY_CONFIG[key]) for key in ("attention", "precision", "conv")}


def config_diff(stored, wanted, ignore=()):
    """The keys whose values differ; a key the stored config predates takes its legacy value."""
    stored = {k: v for k, v in LEGACY_CONFIG.items() if k in wanted} | stored
    keys = (set(stored) | set(wanted)) - set(NOT_IN_CONFIG_IDENTITY) - set(ignore)
    return sorted(k for k in keys if stored.get(k) != wanted.get(k))


# The code this process runs is the dmap.py it imported, which may no longer be the one on disk
# (a commit or pull during a days-long grid): identify what was loaded.
_LOADED = Path(__file__).read_bytes()
LOADED_SHA256 = hashlib.sha256(_LOADED).hexdigest()
LOADED_GIT_BLOB = hashlib.sha1(b"blob %d\0" % len(_LOADED) + _LOADED).hexdigest()   # git's id of these bytes


def code_version():
    """The git commit checked out when a run (re)starts, whether the dmap.py this process loaded
    differs from that commit's, and the loaded file's sha256."""
    def git(*args):
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None if out.returncode == 0 else None
    try:
        commit, blob = git("rev-parse", "HEAD"), git("rev-parse", "HEAD:./dmap.py")
    except (OSError, subprocess.SubprocessError):
        commit, blob = None, None
    return {"git_commit": commit, "dmap_py_modified": None if blob is None else blob != LOADED_GIT_BLOB,
            "dmap_py_sha256": LOADED_SHA256}


@functools.cache
def machine():
    """The CPU a run or an eval ran on. Numbers repeat on the same CPU model; another one takes
    other kernel paths in MKL / oneDNN, which round differently, and an episode can diverge (a
    Hopper that falls on one CPU hops on another)."""
    import platform
    model = None
    with contextlib.suppress(OSError):
        model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                      if line.startswith("model name")), None)
    return {"cpu_model": model or platform.processor() or platform.machine(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}


def how_switches(code):
    """[{"from_env_step", **HOW_IT_RUNS values}] of a run's segments (code_version() entries with
    Resumable.how's values): the first, and each where train --precision/--conv changed a value.
    A segment that predates these keys changes nothing: a real switch writes them into every
    segment (Resumable._how_switched)."""
    how = [{k: c[k] for k in HOW_IT_RUNS if k in c} for c in code]
    return [{"from_env_step": c["env_step"], **h} for i, (c, h) in enumerate(zip(code, how))
            if i == 0 or any(k in how[i - 1] and v != how[i - 1][k] for k, v in h.items())]


def run_meta(cfg, code, extra):
    """Versions, commit, host and budget of a run (meta.json). code: code_version() at the start
    of each segment of the run, with its env step; a resumed run lists the later ones."""
    import platform
    first, *resumes = code
    ran_on = [c["machine"] for c in code if c.get("machine")]   # a checkpoint may have moved between CPUs
    switches = how_switches(code)
    return {"profile": cfg.profile, "git_commit": first["git_commit"], "dmap_py_modified": first["dmap_py_modified"],
            "dmap_py_sha256": first.get("dmap_py_sha256"), **({"resumes": resumes} if resumes else {}),
            **({"how_it_ran": switches} if len(switches) > 1 else {}),   # train --precision/--conv mid-run
            **({"started_on": ran_on[0]} if any(m != machine() for m in ran_on) else {}),
            "host": platform.node(), "cpu": platform.processor() or platform.machine(), "machine": machine(),
            "versions": {"python": platform.python_version(), "torch": torch.__version__,
                         "numpy": np.__version__, "gymnasium": gym.__version__,
                         "pybullet": pybullet.getAPIVersion()},
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **extra}


CURVE_COLUMNS = ("env_step", "wall_s", "updates", "episodes", "train_return", "train_speed", "alpha",
                 "critic_loss", "actor_loss")


def curve_csv(rows):
    """SAC rows have CURVE_COLUMNS; RMA phase 2 rows have their own (one per round)."""
    columns = tuple(rows[0]) if rows else CURVE_COLUMNS
    lines = [",".join(columns)] + [",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c])
                                            for c in columns) for r in rows]
    return "\n".join(lines) + "\n"


def read_curve(path):
    """curve.csv (SAC or RMA phase 2) as a structured array; a truncated or edited file is one
    clear error."""
    try:
        curve = np.genfromtxt(path, delimiter=",", names=True, invalid_raise=True)
        if curve.dtype.names is None or not {"env_step", "round"} & set(curve.dtype.names):
            raise ValueError("neither an env_step nor a round column")
        return np.atleast_1d(curve)
    except (OSError, ValueError) as e:   # numpy's first line says only "Some errors were detected !"
        lines = [line.strip() for line in str(e).splitlines() if line.strip()]
        detail = next((line for line in lines if line.startswith("Line #")), lines[0] if lines else type(e).__name__)
        raise DmapError(f"{path} is corrupt ({detail}): it is rewritten by training; retrain "
                        "the cell with --force, or restore it from git") from None


_WEIGHTS_CELL = {}   # policy sha256 -> the (env, arch, sigma, seed) its config names


def check_policy_file(d, load=False):
    """policy.pt must be the file whose checksum meta.json recorded (truncation, edits, swaps) and
    hold the weights of the cell whose directory it is in (a policy copied from another cell would
    be evaluated under this one's name); returns meta.json and the loaded policy (of the bytes
    checked, not the file read again: a retrain may replace it in between) when `load`."""
    d = Path(d)
    files = Artifacts.files(d)
    meta = read_json(files.meta, "retrain the cell with --force")
    try:
        data = files.policy.read_bytes()
        ok = hashlib.sha256(data).hexdigest() == meta["policy_sha256"]
    except (OSError, KeyError, TypeError):
        ok = False
    if not ok:
        raise DmapError(f"{files.policy} is missing, corrupt or does not match meta.json: retrain "
                        "the cell with --force")
    state = _torch_load(files.policy, data, POLICY_FIX) if load else None
    try:
        here = Artifacts.cell_at(d)
    except DmapError:   # a cell directory copied elsewhere has no name to compare
        return meta, state
    if meta["policy_sha256"] not in _WEIGHTS_CELL:   # the same bytes hold the same cell: load them once
        loaded = state if state is not None else _torch_load(files.policy, data, POLICY_FIX)
        cfg = loaded.get("config") if isinstance(loaded, dict) else None
        _WEIGHTS_CELL[meta["policy_sha256"]] = tuple(cfg.get(k) for k in ("env", "arch", "sigma", "seed")) \
            if isinstance(cfg, dict) else None
    theirs = _WEIGHTS_CELL[meta["policy_sha256"]]
    if theirs != (here.env, here.arch, here.sigma, here.seed):
        shown = "/".join(map(str, theirs)) if theirs else "no cell's"
        raise DmapError(f"{files.policy} holds the weights of {shown}, not of {here.label}: it was "
                        "copied or moved here; put it back or retrain the cell with --force")
    return meta, state


EVAL_FIELDS = ("returns", "lengths", "distances", "speeds")   # per test body


def results_checksum(data):
    """sha256 over an eval file's per-body lists, stored in it as results_sha256: a number edited
    by hand, or a file cut short, no longer matches."""
    lists = {k: data[k] for k in EVAL_FIELDS if k in data}
    return hashlib.sha256(json.dumps(lists, sort_keys=True).encode()).hexdigest()


def load_eval(path, cell, test_sigma, field="returns", testset="ours"):
    """(per-body values of `field`, the checksum of the policy evaluated) of one eval file of
    `cell`; the values are None for a field the file lacks (speeds before they were kept). A
    DmapError says why a file cannot be used: corrupt, numbers that fail their checksum, another
    cell's or test set's, lists of unequal lengths, or a value that is not finite (`eval` and
    `reproduce` evaluate it again)."""
    try:
        data = json.loads(Path(path).read_text())
        lists = {k: np.asarray(data[k], dtype=np.float64) for k in EVAL_FIELDS if k in data}
        stored, policy = data["testset_sha256"], data["policy_sha256"]
        whose = (data["env"], data["arch"], data["train_sigma"], data["seed"], data["test_sigma"])
        checked = data.get("results_sha256") == results_checksum(data)
    except (ValueError, KeyError, TypeError) as e:
        raise DmapError(f"{path} is corrupt ({type(e).__name__}: {e})") from None
    if whose != (cell.env, cell.arch, cell.sigma, cell.seed, test_sigma):
        raise DmapError(f"{path} is the eval of {'/'.join(map(str, whose[:4]))} on σ {whose[4]}, not of "
                        f"{cell.label} on σ {test_sigma}")
    if stored != load_testset(cell.env, test_sigma, testset)[1]:
        raise DmapError(f"{path} was evaluated on another test set (checksum mismatch)")
    if "returns" not in lists or len({v.shape for v in lists.values()}) != 1 or lists["returns"].ndim != 1:
        raise DmapError(f"{path} is corrupt (its per-body lists differ in length)")
    if not all(np.isfinite(v).all() for v in lists.values()):
        raise DmapError(f"{path} is corrupt (a value that is not finite)")
    if not checked:
        raise DmapError(f"{path}: its per-body numbers fail their checksum (results_sha256: edited, "
                        "or written before eval files carried one)")
    return lists.get(field), policy


# --- Artifacts: the layout of cached cells and the rules of "done" ----------------------------
CellFiles = collections.namedtuple("CellFiles", "meta policy config curve checkpoint warmstart")


class Artifacts:
    """A root of cached cells: the only code that knows where a cell's files are and
    when a cell counts as trained (with which config and profile, intact) or evaluated (on
    which test set and body count)."""

    # A cell's files: this is the only place that spells their names. meta.json is written last (it
    # marks the cell done) and removed first.
    META, POLICY, CONFIG, CURVE, CHECKPOINT = "meta.json", "policy.pt", "config.json", "curve.csv", "checkpoint.pt"
    # a stopped SAC run without its replay buffer (a few MB, not ~300): small enough to commit, so
    # that the run goes on on another machine (Resumable: a warm start, the buffer refilled)
    WARMSTART = "warmstart.pt"
    GOES_ON_WARM = f"goes on from its {WARMSTART} (a warm start: the replay buffer refilled)"   # cells, reproduce
    FILES = (META, POLICY, CONFIG, CURVE, CHECKPOINT, WARMSTART)   # CellFiles' order
    EVALS = "eval_sigma*.json"   # and each eval file's name, eval_path's:
    EVAL_NAME = re.compile(rf"eval_sigma([0-9.]+)(?:_bodies(\d+))?(?:_({'|'.join(TESTSETS)}))?\.json")

    def __init__(self, root):
        self.root = Path(root)

    @classmethod
    def files(cls, d):
        """The paths of cell directory d's files, by role: files(d).policy, .meta, ... (code
        outside this class names a cell's files only so)."""
        return CellFiles(*(Path(d) / name for name in cls.FILES))

    def dir(self, cell):
        return self.root / cell.env / cell.arch / f"sigma{cell.sigma}" / f"seed{cell.seed}"

    def eval_path(self, cell, test_sigma, n_bodies=TESTSET_SIZE, testset="ours"):
        """The body count and the test set are part of an eval's identity: a quick look (--bodies
        5) or the paper's bodies get their own file and never overwrite our full results."""
        tail = ("" if n_bodies == TESTSET_SIZE else f"_bodies{n_bodies}") + \
            ("" if check_choice("test set", testset, TESTSETS) == "ours" else f"_{testset}")
        return self.dir(cell) / f"eval_sigma{test_sigma}{tail}.json"

    @classmethod
    def eval_files(cls, d):
        """cell directory d's eval files, as (path, (test σ, body count, test set)); the key is
        None for a file whose name is not an eval file's (eval_sigma<σ>[_bodies<n>][_paper].json)."""
        for path in sorted(Path(d).glob(cls.EVALS)):
            m = cls.EVAL_NAME.fullmatch(path.name)
            yield path, m and (float(m.group(1)), int(m.group(2) or TESTSET_SIZE), m.group(3) or "ours")

    def cell_dirs(self):
        """Every cell directory under the root, sorted."""
        return sorted(p for p in self.root.glob("*/*/sigma*/seed*") if p.is_dir())

    @staticmethod
    def cell_at(d):
        """The cell whose directory is d (.../<env>/<arch>/sigma<σ>/seed<k>)."""
        d = Path(d)
        try:
            return Cell(d.parents[2].name, d.parents[1].name, float(d.parent.name.removeprefix("sigma")),
                        int(d.name.removeprefix("seed")))
        except (IndexError, ValueError):
            raise DmapError(f"{d} is not a cell directory (<env>/<arch>/sigma<σ>/seed<k>)") from None

    def status(self, cfg):
        """'done', 'resume', 'warm' or 'new' for training cfg's cell: 'resume' from checkpoint.pt,
        else 'warm' from warmstart.pt (no replay buffer). A stored config that differs is refused,
        but for a run in progress given a new budget (env steps only end the loop: stopping at the
        old one and going on is the run the new budget makes, so nothing is trained twice) or asked
        to compute in another precision or conv from here (HOW_IT_RUNS; Resumable records it)."""
        d = self.dir(cfg.cell)
        run = self.CHECKPOINT if (d / self.CHECKPOINT).exists() else self.WARMSTART
        for name, stored in ((self.CONFIG, d / self.CONFIG), (run, d / run)):
            if not stored.exists():
                continue
            saved = {"config": read_json(stored, "retrain the cell with --force")} if name == self.CONFIG \
                else _torch_load(stored, peek=True, fix=self._fix(d, name))
            old, wanted = saved["config"], cfg.as_dict()
            diff = config_diff(old, wanted, ignore=HOW_IT_RUNS if name == run else ())
            if diff == ["env_steps"] and name == run and saved["run"]["step"] <= cfg.env_steps:
                return "resume" if run == self.CHECKPOINT else "warm"
            if diff:
                shown = ", ".join(f"{k}: stored {old.get(k)!r} != asked {wanted.get(k)!r}" for k in diff)
                why = " (a finished run cannot take a new budget: its replay is gone)" if diff == ["env_steps"] else ""
                raise DmapError(f"{d} holds a cell with another config ({shown}){why}: pass --force to retrain it")
            if name == self.CONFIG and (d / self.META).exists():
                self.intact(cfg.cell)
                return "done"
        return "resume" if run == self.CHECKPOINT else "warm" if (d / run).exists() else "new"

    def _fix(self, d, name):
        """What to do about a corrupt run file `name` of cell directory d."""
        if name == self.CHECKPOINT and (d / self.WARMSTART).exists():
            return f"delete it and rerun: the run goes on from the {self.WARMSTART} beside it (a warm start)"
        return "delete it and rerun (a checkpoint restarts its cell from scratch)"

    def run_config(self, cell):
        """The config of the run the cell holds: its config.json, else its checkpoint.pt's, else its
        warmstart.pt's; None when it holds none. A file that cannot be read raises (DmapError, OSError)."""
        d = self.dir(cell)
        if (d / self.CONFIG).exists():
            return read_json(d / self.CONFIG, "")
        for name in (self.CHECKPOINT, self.WARMSTART):
            if (d / name).exists():
                return _torch_load(d / name, peek=True)["config"]
        return None

    def how_it_ran(self, cell):
        """The HOW_IT_RUNS values of the run the cell holds (run_config; a key it predates: its
        legacy value); {} when it holds none or it cannot be read (status() then says why)."""
        with contextlib.suppress(DmapError, OSError, KeyError, TypeError):
            if (stored := self.run_config(cell)) is not None:
                return {k: stored.get(k, LEGACY_CONFIG[k]) for k in HOW_IT_RUNS if applies(k, cell.arch)}
        return {}

    def retrain(self, cfg):
        """--force: 'resume' (or 'warm') an unfinished run of exactly cfg (a forced run that was
        stopped: the same command resumes it); else remove the cell's weights, curve, checkpoint and eval
        files (meta.json first: it marks the cell done) and start 'new'."""
        d = self.dir(cfg.cell)
        for name, status in ((self.CHECKPOINT, "resume"), (self.WARMSTART, "warm")):
            if (d / name).exists() and not (d / self.META).exists():
                with contextlib.suppress(DmapError):   # a corrupt checkpoint is discarded below
                    if not config_diff(_torch_load(d / name, peek=True)["config"], cfg.as_dict()):
                        return status
        for name in self.FILES:
            (d / name).unlink(missing_ok=True)
        for path in d.glob(self.EVALS):
            path.unlink()
        return "new"

    @contextlib.contextmanager
    def lock(self, cell, log=print):
        """One trainer per cell, across processes and drivers (flock on <cell>/.lock; a second one waits)."""
        import fcntl
        d = self.dir(cell)
        created = [p for p in (d, *d.parents) if not p.exists()]   # what a refused run must not leave behind
        d.mkdir(parents=True, exist_ok=True)
        while True:
            f = open(d / ".lock", "w")
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                log(f"{d}: another process is training this cell, waiting for it")
                fcntl.flock(f, fcntl.LOCK_EX)
            # the holder we waited for may have removed the file (a refused run leaves no trace):
            # a lock on that unlinked file excludes nobody, so take the one now at the path
            with contextlib.suppress(FileNotFoundError):
                if os.stat(d / ".lock").st_ino == os.fstat(f.fileno()).st_ino:
                    break
            f.close()
            d.mkdir(parents=True, exist_ok=True)
        # from a trainer killed mid-write (SIGKILL; a checkpoint is ~300 MB): only trainers, holding this lock,
        # write them
        for leftover in (*d.glob(f".{self.CHECKPOINT}.*.tmp"), *d.glob(f".{self.WARMSTART}.*.tmp")):
            leftover.unlink(missing_ok=True)
        with f:
            try:
                yield d
            finally:   # refused before it began: no trace, removed while the lock is still held
                with contextlib.suppress(OSError):   # another run may have begun in a parent meanwhile
                    if created and [p.name for p in d.iterdir()] == [".lock"]:
                        (d / ".lock").unlink()
                        for p in created:
                            p.rmdir()

    def training_now(self, cell):
        """Whether a trainer holds cell's lock at this moment (a stopped run holds none). The shared
        lock taken to ask is released at once."""
        import fcntl
        try:
            with open(self.dir(cell) / ".lock") as f:
                try:
                    fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
                except BlockingIOError:
                    return True
                return False
        except FileNotFoundError:
            return False

    def intact(self, cell):
        """(meta.json, config.json) of the weights `cell` evaluates (dmap-ne: the dmap cell's),
        checked: policy.pt is the one meta.json names and this cell's, and an RMA cell's Oracle is
        still the one it was distilled from (a retrained Oracle leaves it stale). DmapError: what
        is wrong."""
        d = self.dir(cell.source)
        meta, _ = check_policy_file(d)
        config = read_json(d / self.CONFIG, "retrain the cell with --force")
        check_config_types(d / self.CONFIG, config)
        oracle = self.dir(cell.source.needs) / self.META if cell.source.needs else None
        if oracle is not None and oracle.exists() and "oracle_policy_sha256" in meta and \
                read_json(oracle, "retrain that cell with --force").get("policy_sha256") != meta["oracle_policy_sha256"]:
            raise DmapError(f"{d} was distilled from an Oracle that has since been retrained ({oracle.parent}): "
                            "retrain it with --force")
        return meta, config

    def problem(self, cell):
        """Why the trained weights `cell` evaluates cannot be used (corrupt, another cell's, a stale
        RMA cell); None when they are intact or not trained (no meta.json, which marks them done)."""
        if not (self.dir(cell.source) / self.META).exists():
            return None
        try:
            self.intact(cell)
        except (OSError, DmapError) as e:
            return str(e)
        return None

    def meta(self, cell, profile=None):
        """meta.json of the weights `cell` evaluates (dmap-ne: the dmap cell's) if they are trained
        and intact, and, when `profile` is given, trained with that profile's config (a flag that
        overrode a value makes another budget, whatever the profile's name); else None. Precision
        and conv do not count: a bf16 or banded cell is a result of its profile on any machine."""
        try:
            meta, stored = self.intact(cell)
        except (OSError, DmapError):
            return None
        if profile is not None and (meta.get("profile") != profile or config_diff(
                stored, TrainConfig.for_cell(cell.source, profile).as_dict(), ignore=HOW_IT_RUNS)):
            return None
        return meta

    def trained(self, cell, profile=None):
        """The directory of the weights `cell` evaluates if meta() finds them; else None. Whether
        a cell must be retrained for another config is status()'s question, not this one."""
        return None if self.meta(cell, profile) is None else self.dir(cell.source)

    def results(self, point, seeds, test_sigma, n_bodies=TESTSET_SIZE, profile=None, field="returns",
                testset="ours"):
        """{seed: per-body `field` (returns, speeds, ...)} of the given seeds of a Point that were
        evaluated on the first n_bodies bodies of `testset`, from the policy now in the cell (an
        eval of weights since retrained does not count), trained with `profile`'s config when
        given: a table never mixes budgets."""
        found = {}
        for seed in seeds:
            c = point.seed(seed)
            if not self.eval_path(c, test_sigma, n_bodies, testset).exists() or (meta := self.meta(c, profile)) is None:
                continue
            values = self.evaluated(c, test_sigma, n_bodies, testset, meta["policy_sha256"], field)
            if values is not None:
                found[seed] = values
        return found

    def evaluated(self, cell, test_sigma, n_bodies, testset, policy_sha256, field="returns", log=None):
        """The per-body `field` of cell's eval file on test_sigma where it counts: intact (its
        checksums), of these n_bodies, and of the policy `policy_sha256`; else None. An unusable
        file is not evaluated (log, if given, says why): the grid evaluates it again."""
        path = self.eval_path(cell, test_sigma, n_bodies, testset)
        if not path.exists():
            return None
        try:
            values, policy = load_eval(path, cell, test_sigma, field, testset)
        except DmapError as e:
            if log:
                log(f"{e}: evaluating it again")
            return None
        # files from before speeds were kept have no `speeds`: they count as not evaluated
        return values if values is not None and len(values) == n_bodies and policy == policy_sha256 else None

    def state(self, cell, profile, n_bodies, testset="ours"):
        """'evaluated', 'trained' (not evaluated on every test sigma), 'broken' (problem() says
        why) or 'missing'."""
        if self.problem(cell):
            return "broken"
        if all(self.results(cell.point, [cell.seed], t, n_bodies, profile, testset=testset) for t in SIGMAS_TEST):
            return "evaluated"
        return "trained" if self.trained(cell, profile) is not None else "missing"


def finish_cell(d, cfg, actor, run, device, threads, **extra):
    """Write policy.pt, config.json, curve.csv, then meta.json (its presence marks the cell done);
    run: the RunState of section 8."""
    files = Artifacts.files(d)
    sha = save_torch_atomic(files.policy, {"config": cfg.as_dict(), "actor": actor.state_dict()})
    write_atomic(files.config, json.dumps(cfg.as_dict(), indent=2, sort_keys=True) + "\n")
    write_atomic(files.curve, curve_csv(run.curve))
    meta = run_meta(cfg, run.code, {"env_steps": run.step, "updates": run.updates, "wall_s": round(run.wall_s, 1),
                                    "device": device, "threads": threads, "policy_sha256": sha, **extra})
    write_atomic(files.meta, json.dumps(meta, indent=2) + "\n")


def load_policy(d):
    """The trained actor of a cell (eval mode), checked against the checksum in its meta.json."""
    files = Artifacts.files(d)
    for path in (files.policy, files.meta):
        if not path.exists():
            raise DmapError(f"{path.parent} has no {path.name}: train the cell first (python dmap.py train ...)")
    _, state = check_policy_file(d, load=True)
    cfg = state["config"]
    actor, _ = build_nets(cfg["arch"], cfg["env"], **net_options(cfg))
    actor.load_state_dict(state["actor"])
    return actor.eval().requires_grad_(False), cfg


# =============================================================================================
# 8. Training
# Owns `train`: one resumable SAC run or RMA phase 2 that writes one cell, its
# checkpoints, signals and curves. Uses sections 1-7.
# =============================================================================================

def pick_device(device):
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise DmapError("--device cuda: no CUDA device is visible to torch (use --device cpu)")
    return device


def _env_seed(seed, step):
    """The workers' reset seed at (re)start: a fresh stream per resume, the same for a rerun."""
    return int(np.random.SeedSequence((seed, step)).generate_state(1)[0])


class Interrupted(Exception):
    """SIGINT/SIGTERM stopped a run (a trainer: its checkpoint was written; eval and the grid: what
    was written is kept); rerun to resume. The CLI exits 128 + signum (130 for Ctrl-C, 143 for SIGTERM)."""

    def __init__(self, message, signum):
        super().__init__(message, int(signum))
        self.signum = int(signum)

    def __str__(self):
        return self.args[0]


@contextlib.contextmanager
def _stop_signals():
    """Turn SIGINT/SIGTERM into a flag the loop reads between steps (a checkpoint, then exit),
    passed on to the processes in flag["workers"] (a grid's pool: a terminal's Ctrl-C reaches
    them too, a SIGTERM to the driver alone would not)."""
    flag = {"signal": None, "workers": []}

    def handler(signum, frame):
        flag["signal"] = signum
        for pid in flag["workers"]:
            with contextlib.suppress(OSError):   # gone already, or its pid reused
                os.kill(pid, signum)
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class RNG:
    """torch's generators and, if given, a numpy generator: one part of a checkpoint."""

    def __init__(self, numpy_rng=None):
        self.numpy = numpy_rng

    def state_dict(self):
        state = {"torch": torch.get_rng_state()}
        if self.numpy is not None:
            state["numpy"] = self.numpy.bit_generator.state
        if torch.cuda.is_available():
            state["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state):
        torch.set_rng_state(state["torch"])
        if self.numpy is not None:
            self.numpy.bit_generator.state = state["numpy"]
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda"])


SUMS_ZERO = {"n": 0, "critic": 0.0, "actor": 0.0}   # updates since the last curve row, their summed losses


@dataclasses.dataclass
class RunState:
    """What a training run has done; saved in its checkpoint, so a resume carries on from it."""
    step: int = 0            # env steps (every env worker's, summed)
    updates: int = 0         # gradient updates (RMA: adapter minibatches)
    wall_s: float = 0.0
    curve: list = dataclasses.field(default_factory=list)     # curve.csv rows
    code: list = dataclasses.field(default_factory=list)      # code_version() at each (re)start
    # SAC
    credit: float = 0.0      # updates owed (utd x env steps), paid in whole updates
    refill_until: int = 0    # after a warm start: no updates (none owed) until this env step
    episodes: int = 0
    recent: list = dataclasses.field(default_factory=list)    # (return, speed) of the last 10 episodes
    losses: dict = dataclasses.field(default_factory=lambda: dict(SUMS_ZERO))   # since the last curve row
    # RMA phase 2
    round: int = 0
    returns: list = dataclasses.field(default_factory=list)   # the student's returns in this round
    oracle_sha256: str = None   # the teacher's policy.pt: a resume must regress onto the same z(p)

    def pay(self, owed):
        """Add `owed` updates to the credit; return the whole ones, paid now."""
        self.credit += owed
        n = int(self.credit)
        self.credit -= n
        return n

    @classmethod
    def from_dict(cls, saved):
        state = cls(**{f.name: saved[f.name] for f in dataclasses.fields(cls) if f.name in saved})
        # checkpoints from before speeds were logged hold bare returns
        state.recent = [r if isinstance(r, (tuple, list)) else (r, float("nan")) for r in state.recent]
        return state


class Resumable:
    """The skeleton every training run shares (SAC and RMA phase 2), used as `with ... as run`:
    run.state is a RunState, new or resumed from the cell's checkpoint.pt along with the learner's
    `parts` (name -> object with state_dict / load_state_dict). SIGINT/SIGTERM are held until the
    loop's next run.stop_point(), which checkpoints and raises Interrupted; run.finish() writes
    the cell and drops the checkpoint.

    `warm`: the parts that warmstart.pt holds too, written beside every checkpoint.pt (SAC: all but
    the replay buffer). Where only it is left (a checkpoint does not travel to another machine; this
    small file can be committed) the run goes on from it with the other parts new (status 'warm'):
    run.warm_started is then True and state.code says so, for meta.json."""

    def __init__(self, d, cfg, status, parts, log, resumed=lambda s: f"at env step {s.step} ({s.updates} updates)",
                 warm=()):
        self.d, self.cfg, self.parts, self.warm = d, cfg, parts, warm
        files = Artifacts.files(d)
        self.path, self.warm_path, self.state = files.checkpoint, files.warmstart, RunState()
        self.warm_started = status == "warm"
        budget_from = None
        if status in ("resume", "warm"):
            saved = _torch_load(self.path if status == "resume" else self.warm_path)
            for name in parts if status == "resume" else warm:
                parts[name].load_state_dict(saved[name])
            self.state = RunState.from_dict(saved["run"])
            before = saved["config"].get("env_steps")
            budget_from = before if before != cfg.env_steps else None
            log(f"{d}: resuming {resumed(self.state)}" + (f", its budget changed from {budget_from:,} to "
                                                          f"{cfg.env_steps:,} env steps" if budget_from else "")
                + (f"; from {Artifacts.WARMSTART}, without {', '.join(sorted(set(parts) - set(warm)))}: a warm start, "
                   "not the numbers of one uninterrupted run" if self.warm_started else ""))
            self._how_switched(saved["config"], log)
            was = (self.state.code[-1].get("machine") if self.state.code else None) or machine()
            if was != machine():   # a checkpoint copied from another machine resumes, and says so
                log(f"{d}: the checkpoint was written on {was['cpu_model']} ({was['torch_cpu_capability']}); "
                    f"from here it runs on {machine()['cpu_model']} ({machine()['torch_cpu_capability']}): "
                    "its numbers are no longer those of one uninterrupted run on either CPU")
        # the code and CPU that run from here: meta.json names the commit the run started at, and resumes
        self.state.code.append({"env_step": self.state.step, **code_version(), "machine": machine(), **self.how(cfg),
                                **({"env_steps_before": budget_from} if budget_from else {}),
                                **({"warm_start": True} if self.warm_started else {})})
        self._clock = self._saved = time.perf_counter()

    @staticmethod
    def how(cfg):
        """The HOW_IT_RUNS values of a run segment that uses them (an arch with a history encoder)."""
        return {k: getattr(cfg, k) for k in HOW_IT_RUNS} if ARCH[cfg.arch].encoder else {}

    def _how_switched(self, stored, log):
        """A run asked to go on in another precision or conv (train --precision/--conv): said here;
        the segments before it take the stored values they predate (no run could switch then)."""
        now = self.how(self.cfg)
        before = {k: stored.get(k, LEGACY_CONFIG[k]) for k in now}
        changed = [k for k in now if now[k] != before[k]]
        if not changed:
            return
        for segment in self.state.code:
            for k, v in before.items():
                segment.setdefault(k, v)
        log(f"{self.d}: goes on in {', '.join(f'{k} {now[k]}' for k in changed)} from env step {self.state.step:,} "
            f"(so far {', '.join(f'{k} {before[k]}' for k in changed)}), as asked: its numbers are no longer those "
            "of one run in either")

    def __enter__(self):
        self._signals = _stop_signals()
        self.stop = self._signals.__enter__()
        return self

    def __exit__(self, *exc):
        return self._signals.__exit__(*exc)

    def tick(self):
        """Add the wall time since the last tick to state.wall_s."""
        now = time.perf_counter()
        self.state.wall_s += now - self._clock
        self._clock = now

    def checkpoint(self, **states):
        """Write checkpoint.pt (and curve.csv, warmstart.pt) atomically; `states` replace parts'
        current ones."""
        self.tick()
        self._saved = self._clock
        states = {name: part.state_dict() for name, part in self.parts.items()} | states
        if self.state.curve:
            write_atomic(Artifacts.files(self.d).curve, curve_csv(self.state.curve))
        head = {"config": self.cfg.as_dict(), "run": dataclasses.asdict(self.state)}
        save_torch_atomic(self.path, head | states)
        if self.warm:
            save_torch_atomic(self.warm_path, head | {name: states[name] for name in self.warm})

    def stale(self):
        """Whether the last checkpoint (or the start) is CHECKPOINT_WALL_S of wall time old."""
        return time.perf_counter() - self._saved >= CHECKPOINT_WALL_S

    def stop_point(self, where, **states):
        """If a signal came: checkpoint, then raise Interrupted (the CLI exits 128 + signum)."""
        signum = self.stop["signal"]
        if signum is not None:
            self.checkpoint(**states)
            raise Interrupted(f"{self.cfg.cell.label}: stopped by signal {signum} {where}; checkpoint "
                              "written, rerun the same command to resume", signum)

    def finish(self, actor, device, threads, **extra):
        """Write the cell; a signal held during that save still stops the caller (128 + signum),
        with the cell complete: there is nothing to resume."""
        self.tick()
        finish_cell(self.d, self.cfg, actor, self.state, device, threads, **extra)
        self.path.unlink(missing_ok=True)
        self.warm_path.unlink(missing_ok=True)
        if self.stop["signal"] is not None:
            raise Interrupted(f"{self.cfg.cell.label}: stopped by signal {self.stop['signal']} during the final "
                              "save; the cell is complete (nothing to resume)", self.stop["signal"])


def _progress(enabled, length, label):
    """A progress bar on a terminal; elsewhere (logs, pipes) the loop prints a line per curve row."""
    if not (enabled and sys.stderr.isatty()):
        return contextlib.nullcontext(None)
    return click.progressbar(length=length, label=label, show_eta=True, show_pos=True, file=sys.stderr,
                             item_show_func=lambda info: info)


def sac_updates(sac, replay, n, batch_size, history, state):
    """n SAC updates on replay samples (PER priorities refreshed), their losses added to
    state.losses (checkpointed with it: a resumed curve row averages all of its updates).
    A non-finite loss stops the run; its last checkpoint is kept."""
    for _ in range(n):
        slots, batch, weights = replay.sample(batch_size, history)
        out, td = sac.update(batch, weights)
        if replay.tree is not None:
            replay.update_priorities(slots, td)
        critic, actor = float(out["critic_loss"]), float(out["actor_loss"])
        if not math.isfinite(critic + actor):
            raise DmapError(f"the SAC loss became {critic + actor} at env step {state.step} (update {state.updates}): "
                            "stopped; the last good checkpoint is kept")
        losses = state.losses
        losses.update(n=losses["n"] + 1, critic=losses["critic"] + critic, actor=losses["actor"] + actor)
        state.updates += 1


def curve_row(state, sac):
    """One curve.csv row: the means of the last 10 episodes and of the losses since the last row."""
    losses = state.losses
    recent = np.array(state.recent[-10:], float).reshape(-1, 2)   # (return, speed)
    mean = recent.mean(0) if len(recent) else (float("nan"),) * 2
    n = losses["n"] or float("nan")
    return {"env_step": state.step, "wall_s": round(state.wall_s, 3), "updates": state.updates,
            "episodes": state.episodes, "train_return": float(mean[0]), "train_speed": float(mean[1]),
            "alpha": float(sac.log_alpha.detach().exp()),
            "critic_loss": losses["critic"] / n, "actor_loss": losses["actor"] / n}


def crossed(step, every, num_envs):
    """Rows and checkpoints fall at multiples of `every` env steps, across resumes too."""
    return step // every > (step - num_envs) // every


def _started(cfg, device, threads):
    """Where every training run starts: its device, its torch threads, torch's seed."""
    device = pick_device(device)
    torch.set_num_threads(check_positive("threads", threads))
    torch.manual_seed(cfg.seed)
    return device


def act(actor, rollout, device):
    """The actor's sampled action for every env worker (no gradient)."""
    with torch.no_grad():
        mean, log_std, _ = actor(pick(rollout.obs_tensors(device), actor))
        return squashed_sample(mean, log_std)[0].cpu().numpy()


class Reporter:
    """What a SAC run shows and records after each step: a curve.csv row every log_every env
    steps (the last 10 episodes, the losses since the last row), and the bar on a terminal or,
    elsewhere, a log line per row."""

    def __init__(self, cfg, state, bar, progress, log):
        self.cfg, self.s, self.bar, self.log, self.lines = cfg, state, bar, log, progress and bar is None
        if bar is not None:
            bar.update(state.step)
        self.t0, self.step0, self.updates0, self.rate = time.perf_counter(), state.step, state.updates, None

    def __call__(self, sac):
        s, cfg = self.s, self.cfg
        row = crossed(s.step, cfg.log_every, cfg.num_envs) or s.step >= cfg.env_steps
        if row:   # the rate since the last row: since the start it would count the fast steps before learning
            now = time.perf_counter()
            learning = s.updates > self.updates0   # a row without updates (before learning, a warm refill) runs fast
            self.rate, self.t0, self.step0, self.updates0 = (s.step - self.step0) / (now - self.t0), now, s.step, s.updates
        status = (f"{self.rate:.0f} steps/s, " if self.rate else "") + (
            "last episode: return {:.0f}, {:.2f} m/s".format(*s.recent[-1]) if s.recent else "no episode finished yet")
        if row:
            s.curve.append(curve_row(s, sac))
            s.losses = dict(SUMS_ZERO)
            if self.lines:   # a terminal's bar shows its own ETA
                left = (cfg.env_steps - s.step) / self.rate / 3600 if self.rate and learning else 0
                self.log(f"{cfg.cell.label}: step {s.step}/{cfg.env_steps}, {s.updates} updates, {status}"
                         + (f"; {left:.1f} h left at this row's rate" if left > 0 else ""))
        if self.bar is not None:
            self.bar.update(cfg.num_envs, status)


def _replay_line(replay, cfg, device, threads):
    raw = 4 + 4 * sum(replay.data[k][0, 0].numel() for k in ("pair", "next_state", "reward", "terminated", "morphology"))
    n = replay.cap * cfg.num_envs
    return (f"replay: {n} transitions, {replay.nbytes() / 2**20:.1f} MiB ({replay.nbytes() / n / raw:.2f}x the raw "
            f"transition size), {'prioritised' if replay.tree is not None else 'uniform'}; device {device}, "
            f"{threads} thread(s); precision {cfg.precision} ({precision_reason(cfg.arch, cfg.precision, device)})"
            + (f", fp32 conv {cfg.conv}" if cfg.conv else ""))


def train_sac(cfg, d, status, device, threads, progress, log):
    """The SAC loop of one cell (the caller holds its lock and decided new / resume): act (uniform
    noise before learning_starts), step every env worker while the updates it pays for run,
    store, log, checkpoint."""
    device = _started(cfg, device, threads)
    rng = np.random.default_rng(cfg.seed)
    sac = SAC(cfg.arch, cfg.env, sac_hparams(cfg), device, **net_options(cfg.as_dict()))
    replay = Replay(cfg.env, cfg.num_envs, cfg.buffer_size, cfg.prioritized, device, cfg.per_weights)
    history = "history" in sac.actor.inputs + sac.critic.inputs
    n_a, n_envs = ENV[cfg.env].dims[1], cfg.num_envs
    with Resumable(d, cfg, status, {"sac": sac, "replay": replay, "rng": RNG(rng)}, log, warm=("sac", "rng")) as run:
        s = run.state
        if run.warm_started:   # an empty buffer: the next learning_starts steps refill it before updates go on
            s.refill_until = s.step + cfg.learning_starts
            log(f"{d}: the replay buffer refills with the next {cfg.learning_starts:,} env steps (the policy's, "
                f"uniform before learning_starts) before the updates go on at env step {s.refill_until:,}; those "
                "steps owe none")
        log(_replay_line(replay, cfg, device, threads))
        with _progress(progress, cfg.env_steps, cfg.cell.label) as bar, contextlib.closing(Rollout(
                cfg.env, cfg.sigma, n_envs, _env_seed(cfg.seed, s.step), time_limit=cfg.time_limit)) as rollout:
            report = Reporter(cfg, s, bar, progress, log)
            while s.step < cfg.env_steps:
                learning = s.step >= cfg.learning_starts
                action = act(sac.actor, rollout, device) if learning else \
                    rng.uniform(-1, 1, (n_envs, n_a)).astype(np.float32)
                n = s.pay(cfg.utd * n_envs if learning and s.step >= s.refill_until else 0.0)
                # the env workers step while the n updates run here; the transitions go to replay
                finished = rollout.step(action, replay, work=lambda: sac_updates(sac, replay, n, cfg.batch_size,
                                                                                 history, s))
                s.step, s.episodes, s.recent = s.step + n_envs, s.episodes + len(finished), (s.recent + finished)[-10:]
                run.tick()
                report(sac)
                run.stop_point(f"at env step {s.step}")
                if crossed(s.step, cfg.checkpoint_every, n_envs) or run.stale():
                    run.checkpoint()
        run.finish(sac.actor, device, threads, replay_bytes=replay.nbytes())
    log(f"{d}: trained {s.step} env steps, {s.updates} updates in {s.wall_s:.0f} s")
    return d


def _fit_adapter(actor, opt, data, cfg, stop):
    """rma_epochs passes over every stored step, MSE of adapter(H) onto z(p); the last epoch's
    mean, or None when a signal arrived (the caller restores the state from before the fit)."""
    slots = (torch.arange(data.n_envs, device=data.device)[:, None] * data.cap
             + torch.arange(data.n, device=data.device)).reshape(-1)
    for _ in range(cfg.rma_epochs):
        total = 0.0
        for batch_slots in slots[torch.randperm(len(slots), device=data.device)].split(cfg.rma_batch_size):
            if stop["signal"] is not None:
                return None
            obs = data.gather(batch_slots)["obs"]
            with torch.no_grad():
                target = actor.oracle.encoder(obs["morphology"])
            loss = F.mse_loss(actor.adapter(obs["history"]), target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(batch_slots)
    return total / len(slots)


def train_rma(cfg, artifacts, d, status, device, threads, progress, log):
    """RMA phase 2 (paper: "The morphology encoding can be regressed from experience"): regress a
    TCN adapter onto the frozen Oracle's z(p), on histories
    the student itself gathers; the Oracle cell of the same (env, sigma, seed) is trained first.
    Resumable like train_sac: a checkpoint after every round and on SIGINT/SIGTERM."""
    device = _started(cfg, device, threads)
    teacher = cfg.cell.needs.arch   # ArchSpec.needs: the cell whose policy phase 2 distils
    oracle_cfg = dataclasses.replace(cfg, arch=teacher, precision=default_precision(teacher, device), conv=None,
                                     **{f.name: None for f in dataclasses.fields(cfg) if f.name.startswith("rma_")})
    oracle_dir = artifacts.dir(cfg.cell.needs)
    if artifacts.trained(cfg.cell.needs, cfg.profile) is None:   # a trained one is used as it is
        log(f"{d}: RMA phase 2 needs the {ARCH[teacher].label} cell {oracle_dir}: training it first")
        train(oracle_cfg, artifacts.root, device, threads, False, progress, log)
    oracle, _ = load_policy(oracle_dir)
    oracle_sha = json.loads(Artifacts.files(oracle_dir).meta.read_text())["policy_sha256"]
    actor = ARCH_NETS[cfg.arch][0](*ENV[cfg.env].dims, precision=cfg.precision, conv=cfg.conv)   # no critic: none learns
    actor.oracle.load_state_dict(oracle.state_dict())
    actor.to(device)
    opt = torch.optim.Adam(actor.adapter.parameters(), lr=cfg.rma_lr)
    steps = cfg.rma_rounds * cfg.rma_episodes * cfg.rma_max_steps
    data = Replay(cfg.env, cfg.num_envs, cfg.num_envs * (steps + 2 * T + 1), False, device)
    learner = {"adapter": actor.adapter, "opt": opt, "rng": RNG()}
    with Resumable(d, cfg, status, learner | {"data": data}, log, resumed=lambda s: (
            f"RMA phase 2 at round {s.round + 1} ({len(s.returns)} episodes in)")) as run:
        s = run.state
        if s.oracle_sha256 not in (None, oracle_sha):
            raise DmapError(f"{oracle_dir} was retrained after this RMA run began (another policy.pt): "
                            "its checkpoint regresses onto the old Oracle's z(p); pass --force to start phase 2 again")
        s.oracle_sha256 = oracle_sha
        with contextlib.closing(Rollout(cfg.env, cfg.sigma, cfg.num_envs, _env_seed(cfg.seed, s.step),
                                        max_episode_steps=cfg.rma_max_steps)) as rollout:
            while s.round < cfg.rma_rounds:
                while len(s.returns) < cfg.rma_episodes:    # the student acts: its own histories
                    s.returns += [ret for ret, _ in rollout.step(act(actor, rollout, device), data)]
                    s.step += cfg.num_envs
                    run.stop_point(f"in RMA round {s.round + 1}")
                before_fit = copy.deepcopy({name: part.state_dict() for name, part in learner.items()})
                loss = _fit_adapter(actor, opt, data, cfg, run.stop)
                run.stop_point(f"in RMA round {s.round + 1}", **before_fit)   # a stopped fit restarts
                s.updates += cfg.rma_epochs * math.ceil(data.n * data.n_envs / cfg.rma_batch_size)
                s.curve.append({"round": s.round, "env_step": s.step, "samples": data.n * data.n_envs,
                                "student_return": float(np.mean(s.returns)), "regression_loss": loss})
                if progress:
                    log(f"{d}: round {s.round + 1}/{cfg.rma_rounds}, {data.n * data.n_envs} samples, "
                        f"student return {np.mean(s.returns):.0f}, regression loss {loss:.4g}")
                s.round, s.returns = s.round + 1, []
                run.checkpoint()
        run.finish(actor.cpu(), device, threads, oracle_policy_sha256=oracle_sha)
    return d


def config_to_train(artifacts, cell, profile, device="cpu", force=False, log=print, **overrides):
    """The config `train` runs for cell: the profile's and the flags', with the precision and
    conv of the run the cell already holds where no flag sets them (HOW_IT_RUNS: a cell trained
    or started on a machine with other defaults is done, or resumes, as it ran; a flag makes a
    stopped run go on in its value, e.g. fp32 on a machine without native bf16, and Resumable
    records the switch); --force takes this machine's defaults."""
    given = {k: v for k, v in overrides.items() if v is not None}
    kept = {} if force else {k: v for k, v in artifacts.how_it_ran(cell).items() if k not in given}
    cfg = TrainConfig.for_cell(cell, profile, device, **kept | given)
    ours = TrainConfig.for_cell(cell, profile, device, **given)
    changed = {k: getattr(cfg, k) for k in kept if getattr(cfg, k) != getattr(ours, k)}
    if changed and not Artifacts.files(artifacts.dir(cell)).meta.exists():   # a finished cell just is done
        log(f"{artifacts.dir(cell)}: goes on with {', '.join(f'{k} {v}' for k, v in changed.items())}, as its run "
            f"started (this machine's default: {', '.join(str(getattr(ours, k)) for k in changed)}); "
            f"{' '.join(f'--{k} {getattr(ours, k)}' for k in changed)} goes on in the default from here, "
            "--force restarts it with the default")
    return cfg


def train(cfg, root, device="auto", threads=1, force=False, progress=True, log=print):
    """Train one cell into root/<env>/<arch>/sigma<σ>/seed<k> (SAC, or RMA's phase 2); resumable."""
    artifacts = Artifacts(root)
    d = artifacts.dir(cfg.cell)
    if not force and d.is_dir() and not os.access(d, os.W_OK) and artifacts.status(cfg) == "done":
        log(f"{d}: already trained with this config, skipped (read-only: no lock needed)")   # a mounted copy
        return d
    with artifacts.lock(cfg.cell, log) as d:
        status = artifacts.retrain(cfg) if force else artifacts.status(cfg)
        if status == "done":
            log(f"{d}: already trained with this config, skipped (--force retrains)")
            return d
        if ARCH[cfg.arch].phase2:
            return train_rma(cfg, artifacts, d, status, device, threads, progress, log)
        return train_sac(cfg, d, status, device, threads, progress, log)


# =============================================================================================
# 9. Evaluation and statistics
# Owns the zero-shot evaluator, the eval files, mean +- SEM and the paired t-test (paper Appendix,
# "Performance summary"), and `verify`; uses sections 1-8.
# =============================================================================================

# --- Zero-shot evaluation ---------------------------------------------------------------------
EVAL_BATCH = 50  # bodies per policy call, padded: a body's actions never depend on its batch-mates
EVAL_SEED = 0    # test body i resets with seed EVAL_SEED + i (the stock initial joint noise)


def body_chunks(n):
    """The slices of n bodies that evaluate_bodies runs at a time (EVAL_BATCH each); body i
    of a chunk keeps its index range(n)[chunk][i], its reset seed."""
    return [slice(i, min(i + EVAL_BATCH, n)) for i in range(0, n, EVAL_BATCH)]


def com_xy(env):
    """The robot's centre of mass on the floor plane (link masses from PyBullet)."""
    u = env.unwrapped
    client, body = u._p, u.robot.objects[0]
    links = list(range(client.getNumJoints(body)))
    xyz = [client.getBasePositionAndOrientation(body)[0]] + [s[0] for s in client.getLinkStates(body, links)]
    m = u.link_masses()
    return (m[:, None] * np.array(xyz)[:, :2]).sum(0) / m.sum()


class Tracer:
    """evaluate_bodies' observer for the figures' analyses: per body, per step, K (DMAP), the
    (s_t, a_t) pair, the reward and the centre-of-mass speed (com_xy, over the env's dt)."""

    def __init__(self, envs):
        self.envs, self.dt = envs, envs[0].unwrapped.scene.dt
        self.pos = [com_xy(env) for env in envs]
        self.traces = [{"K": [], "x": [], "reward": [], "speed": []} for _ in envs]

    def switched(self, i):
        self.pos[i] = com_xy(self.envs[i])   # the new body's centre: no jump counted as speed

    def acting(self, i, obs, action, extra):
        self.traces[i]["x"].append(np.concatenate([obs["state"], action]))
        if "K" in extra:
            self.traces[i]["K"].append(extra["K"][i].numpy())

    def stepped(self, i, reward):
        new = com_xy(self.envs[i])
        self.traces[i]["speed"].append(float(np.linalg.norm(new - self.pos[i]) / self.dt))
        self.traces[i]["reward"].append(reward)
        self.pos[i] = new

    def result(self):
        return [{k: np.array(v) for k, v in tr.items()} for tr in self.traces]


def _switch_bodies(envs, obs, live, new_bodies, morphology, tracer):
    """evaluate_bodies' mid-episode switch: each live env takes its new body at once."""
    for i in np.flatnonzero(live):
        obs[i] = envs[i].set_morphology(new_bodies[i])
        if tracer:
            tracer.switched(i)
    morphology[:len(new_bodies)] = torch.as_tensor(np.asarray(new_bodies), dtype=torch.float32)


def _act_on_all(actor, padded, obs, ablate):
    """One policy call for every body (the rows past len(obs) are padding): (tanh(mean) of each
    body, extra)."""
    n = len(obs)
    for key in padded.keys() - {"morphology"}:
        padded[key][:n] = torch.as_tensor(np.stack([o[key] for o in obs]))
    with torch.no_grad():
        mean, _, extra = actor(pick(padded, actor), **({"ablate": True} if ablate else {}))
    return torch.tanh(mean[:n]).numpy(), extra


def _step_body(env, i, obs, action, extra, out, tracer):
    """Body i takes its action: its return and length grow in `out`, its distance and speed are
    the latest. Returns whether its episode goes on."""
    if tracer:
        tracer.acting(i, obs[i], action, extra)
    obs[i], reward, terminated, truncated, info = env.step(action)
    out["returns"][i] += reward
    out["lengths"][i] += 1
    out["distances"][i], out["speeds"][i] = info["distance"], info["speed"]
    if tracer:
        tracer.stepped(i, reward)
    return not (terminated or truncated)


def evaluate_bodies(actor, env_name, bodies, indices, ablate=False, batch=EVAL_BATCH,
                    max_episode_steps=MAX_EPISODE_STEPS, trace=False, switch=None):
    """One deterministic episode, a = tanh(mean), per body (body i resets with seed EVAL_SEED +
    indices[i]); all bodies step together and share one policy call per step, padded to `batch`
    rows. Returns {"returns", "lengths", "distances", "speeds"}: arrays over the bodies; a
    distance (m) and speed (m/s) are the torso's at the end. With `trace`, also "traces" (Tracer).
    `switch=(t, bodies2)`: body i becomes bodies2[i] at step t (set_morphology)."""
    n = len(bodies)
    if not 0 < n <= batch:
        raise DmapError(f"evaluate_bodies takes 1..{batch} bodies, got {n}")
    envs = [make_env(env_name, max_episode_steps=max_episode_steps) for _ in range(n)]
    obs = [env.reset(seed=EVAL_SEED + int(i), options={"morphology": p})[0]
           for env, p, i in zip(envs, bodies, indices)]
    padded = {key: torch.zeros((batch,) + value.shape) for key, value in obs[0].items()}
    padded["morphology"] = torch.zeros(batch, bodies.shape[1])
    padded["morphology"][:n] = torch.as_tensor(bodies, dtype=torch.float32)
    out = {"returns": np.zeros(n), "lengths": np.zeros(n, np.int64), "distances": np.zeros(n), "speeds": np.zeros(n)}
    live = np.ones(n, bool)
    tracer = Tracer(envs) if trace else None
    try:
        t = 0
        while live.any():
            if switch is not None and t == switch[0]:
                _switch_bodies(envs, obs, live, switch[1][:n], padded["morphology"], tracer)
            action, extra = _act_on_all(actor, padded, obs, ablate)
            for i in np.flatnonzero(live):
                live[i] = _step_body(envs[i], i, obs, action[i], extra, out, tracer)
            t += 1
    finally:
        for env in envs:
            env.close()
    return out | ({"traces": tracer.result()} if tracer else {})


def trace_bodies(actor, env_name, bodies, max_steps, switch_bodies=None):
    """evaluate_bodies with traces over any number of bodies (in chunks of EVAL_BATCH): the list
    of per-body traces; `switch_bodies[i]` replaces body i at max_steps // 2."""
    traces = []
    for chunk in body_chunks(len(bodies)):
        switch = None if switch_bodies is None else (max_steps // 2, switch_bodies[chunk])
        traces += evaluate_bodies(actor, env_name, bodies[chunk], range(len(bodies))[chunk],
                                  max_episode_steps=max_steps, trace=True, switch=switch)["traces"]
    return traces


def _eval_chunk(args):
    """Worker: evaluate one chunk of test bodies with the cell's actor (one thread)."""
    actor, env_name, bodies, indices, ablate = args
    torch.set_num_threads(1)
    return evaluate_bodies(actor, env_name, bodies, indices, ablate)


@contextlib.contextmanager
def _stopped_by_signals(what):
    """SIGINT/SIGTERM raise Interrupted at once (nothing to checkpoint: written files are kept)."""
    def handler(signum, frame):
        raise Interrupted(f"{what}: stopped by signal {signum}; what was written is kept, rerun the same "
                          "command to do the rest", signum)
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _process_pool(jobs, initializer=None):
    """Forked workers (instant start, as torch's DataLoader does): the parent has only run torch
    single-threaded, so no thread pool is copied half-way."""
    import concurrent.futures
    import multiprocessing
    return concurrent.futures.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork"),
                                                  initializer=initializer)


def _imap_chunks(fn, chunks, jobs):
    """fn over the chunks, in order, as each result comes, in `jobs` eval workers; a stop kills
    the workers (their chunks are thrown away: an eval file is written whole or not at all)."""
    if jobs == 1 or len(chunks) == 1:
        yield from map(fn, chunks)
        return
    pool = _process_pool(min(jobs, len(chunks)), initializer=_die_with_parent)
    try:
        yield from pool.map(fn, chunks)
    except BaseException:
        for p in list(pool._processes.values()):
            p.kill()
        # wait for the pool's manager thread to see the killed workers and close its wakeup pipe:
        # left running, Python's exit hook can write to that pipe as it closes (a Traceback of
        # "Bad file descriptor" after the clean stop message)
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown()


def _map_chunks(fn, chunks, jobs):
    return list(_imap_chunks(fn, chunks, jobs))


def evaluate_cell(root, cell, test_sigmas=SIGMAS_TEST, jobs=1, force=False, n_bodies=TESTSET_SIZE, log=print,
                  testset="ours"):
    """Zero-shot eval of a trained cell on the fixed test sets -> eval_sigma<σ>.json;
    on the paper's bodies (testset "paper") -> eval_sigma<σ>_paper.json.

    dmap-ne reads the dmap cell's weights with every e_j zeroed; its files go to the dmap-ne cell.
    Already evaluated test sigmas are skipped (after their checksum is checked) unless force."""
    check_positive("jobs", jobs)    # before the policy loads: a bad flag, not a missing cell
    artifacts = Artifacts(root)
    env_name, arch, source = cell.env, cell.arch, artifacts.dir(cell.source)
    actor, _ = load_policy(source)   # checked against meta.json once, shared by every chunk
    meta = json.loads(Artifacts.files(source).meta.read_text())
    written, code = [], code_version()
    for test_sigma in test_sigmas:
        path = artifacts.eval_path(cell, test_sigma, n_bodies, testset)
        # redone (exactly, from the same weights): bad files, those from before speeds were kept,
        # and those of weights since retrained
        if not force and artifacts.evaluated(cell, test_sigma, n_bodies, testset, meta["policy_sha256"], "speeds",
                                             log) is not None:
            continue
        bodies, sha = load_testset(env_name, test_sigma, testset)
        bodies = bodies[:n_bodies]
        chunks = [(actor, env_name, bodies[chunk], range(len(bodies))[chunk], ARCH[arch].ablate)
                  for chunk in body_chunks(len(bodies))]
        with _stopped_by_signals(f"eval of {cell.label}"):
            results = _map_chunks(_eval_chunk, chunks, jobs)
        out = {key: np.concatenate([r[key] for r in results]) for key in results[0]}
        returns = out["returns"]
        data = {"env": env_name, "arch": arch, "train_sigma": cell.sigma, "seed": cell.seed,
                "test_sigma": test_sigma, **({} if testset == "ours" else {"testset": testset}),
                "testset_sha256": sha, "profile": meta["profile"],
                "policy_sha256": meta["policy_sha256"], "deterministic": True, "evaluated_at": code,
                "machine": machine(), "returns": returns.round(6).tolist(), "lengths": out["lengths"].tolist(),
                "distances": out["distances"].round(6).tolist(), "speeds": out["speeds"].round(6).tolist()}
        write_atomic(path, json.dumps(data | {"results_sha256": results_checksum(data)}) + "\n")
        log(f"{path}: mean return {returns.mean():.1f}, median speed {np.median(out['speeds']):.2f} m/s "
            f"over {len(returns)} bodies")
        written.append(path)
    return written


def mean_sem(per_seed):
    """Mean +- SEM over every (seed, body) episode."""
    x = np.concatenate(list(per_seed.values()))
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def paired_test(per_seed_a, per_seed_b):
    """Paired t-test across test bodies on per-body means over the seeds both have:
    (mean per-body difference b - a, p, number of seeds paired)."""
    from scipy.stats import ttest_rel
    seeds = sorted(set(per_seed_a) & set(per_seed_b))
    if not seeds:
        return float("nan"), float("nan"), 0
    a = np.mean([per_seed_a[s] for s in seeds], axis=0)
    b = np.mean([per_seed_b[s] for s in seeds], axis=0)
    p = float(ttest_rel(a, b).pvalue) if len(a) > 1 else float("nan")
    return float(np.mean(b - a)), p, len(seeds)


# --- verify: a reviewer's check of the cached cells --------------------------------------------
VERIFY_BODIES = 5   # bodies re-evaluated per eval file: the committed Hopper grid in minutes


def verify_integrity(root):
    """Every checksum chain under root: the test sets; each cell's policy.pt against its
    meta.json (and an RMA cell's Oracle); each eval file against its cell, its test set, its own
    numbers (results_sha256) and the policy now in the cell. Returns (problems: one line each,
    naming the file; the full eval files that passed, as (cell, test sigma, test set, path))."""
    problems, passed = {}, []
    for env_name in ENV_NAMES:
        for sigma in SIGMAS_TEST:
            try:
                load_testset(env_name, sigma)
            except DmapError as e:   # an eval file on it fails with the same line: kept once
                problems[str(e)] = None
    artifacts = Artifacts(root)
    for d in artifacts.cell_dirs():
        try:
            cell = Artifacts.cell_at(d)
            meta = artifacts.intact(cell)[0] if Artifacts.files(artifacts.dir(cell.source)).meta.exists() else None
        except (OSError, DmapError) as e:
            problems[str(e)] = None
            continue
        for path, key in Artifacts.eval_files(d):
            try:
                if key is None:
                    raise DmapError(f"{path}: not an eval file name (eval_sigma<σ>[_bodies<n>][_paper].json)")
                test_sigma, n_bodies, testset = key
                _, policy = load_eval(path, cell, test_sigma, testset=testset)
                if meta is None or policy != meta["policy_sha256"]:
                    raise DmapError(f"{path} is the eval of another policy than the one in "
                                    f"{artifacts.dir(cell.source)} (retrain or re-evaluate the cell)")
            except DmapError as e:
                problems[str(e)] = None
                continue
            if n_bodies == TESTSET_SIZE:
                passed.append((cell, test_sigma, testset, path))
    return list(problems), passed


P_BOLD = 1e-3   # a paired t-test's p below which a difference counts: the paper's bold


def _reevaluate(args):
    """Worker of verify: one eval file's first n bodies evaluated again, against the stored ones.
    (ok, line): bit for bit on the CPU that wrote it; elsewhere a one-sample t-test on the
    per-body return differences, consistent unless p < P_BOLD."""
    from scipy.stats import ttest_1samp
    root, cell, test_sigma, testset, path, n = args
    torch.set_num_threads(1)
    stored = json.loads(Path(path).read_text())
    actor, _ = load_policy(Artifacts(root).dir(cell.source))
    bodies = load_testset(cell.env, test_sigma, testset)[0][:n]
    out = evaluate_bodies(actor, cell.env, bodies, range(len(bodies)), ablate=ARCH[cell.arch].ablate)
    returns, old = np.round(out["returns"], 6), np.asarray(stored["returns"][:len(bodies)])
    name = f"{cell.label} σ {test_sigma}" + ("" if testset == "ours" else f" ({testset}'s bodies)")
    if stored.get("machine") == machine():
        same = returns.tolist() == old.tolist() and out["lengths"].tolist() == stored["lengths"][:len(bodies)]
        return same, f"{name}: {len(bodies)} bodies " + (
            "bit-identical on the CPU that wrote them" if same else f"differ on the CPU that wrote them ({path})")
    diff = returns - old
    p = 1.0 if not diff.any() else float(ttest_1samp(diff, 0.0).pvalue) if len(diff) > 1 else float("nan")
    ok = not p < P_BOLD
    sem = diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else float("nan")
    written_on = (stored.get("machine") or {}).get("cpu_model", "a CPU not recorded")
    return ok, (f"{name}: written on {written_on}, re-evaluated here: mean difference {diff.mean():+.1f} ± "
                f"{sem:.1f} over {len(bodies)} bodies, p = {p:.2g}: "
                + ("consistent" if ok else f"inconsistent ({path})"))


# =============================================================================================
# 10. The reproduce grid
# Owns the plan of a grid (what is cached, what is missing, what it costs) and its executors
# (local pool, Ray), stopped as a whole by a signal. Uses sections 1-9.
# =============================================================================================


# The cost model of a cell (estimates only): seconds per gradient update from its ArchSpec
# (update_s, divided by bf16_speedup where bf16 is the default), per env step from `bench --what
# train` on this project's 2-core machine.
# Fitted to the medium Hopper cells, trained two side by side on the 2 cores (each trainer with
# its 2 env workers): an env step (+ acting, replay) took 1.0-1.6 ms before learning started, and
# the updates 1.6x (DMAP) to 2.0x (Simple) the bench's quiet-core times over the whole run.
EST_STEP_S = 0.0012
EST_SHARED_CORES = 1.7
EST_EVAL_STEP_S = 0.0005     # batched evaluation, per env step
# RMA phase 2, per student env step (acting through the adapter, and its share of the fits):
# wall_s / env_steps of the nine medium σ 0.3 RMA cells (0.0044-0.0138 s), median
EST_RMA_STEP_S = 0.009


def wall_s_per_precision(d, meta, ran):
    """{precision: wall seconds} of the finished run in cell directory d: meta.json's wall_s, split
    where `train --precision` switched it (how_it_ran) at its curve's wall clock, interpolated
    between rows; all of it in `ran` for a run that never switched. Why: Walker DMAP seed 0 ran
    1.59 M of its 2 M steps in fp32, so its hours counted as bf16 priced the next bf16 cell ~1.6x."""
    switches = [s for s in meta.get("how_it_ran", ()) if "precision" in s]
    if len(switches) < 2:
        return {ran: float(meta["wall_s"])}
    curve = read_curve(Artifacts.files(d).curve)
    at = np.interp([s["from_env_step"] for s in switches[1:]], curve["env_step"], curve["wall_s"])
    split = {}
    for s, seconds in zip(switches, np.diff(np.concatenate([[0.0], at, [float(meta["wall_s"])]]))):
        split[s["precision"]] = split.get(s["precision"], 0.0) + float(seconds)
    return split


def _update_s(arch, env_name):
    """Estimated seconds per update: the arch's times on the UPDATE_S_BODIES (ArchSpec.update_s),
    interpolated by the body's history channels N_S + N_A (hopper 18, ant 36)."""
    (lo_s, hi_s), (c_lo, c_hi, c) = ARCH[arch].update_s, (sum(ENV[e].dims[:2]) for e in (*UPDATE_S_BODIES, env_name))
    return lo_s + (hi_s - lo_s) * (c - c_lo) / (c_hi - c_lo)


def _sac_model_s(cell, profile, precision):
    """The cost model's seconds for a SAC cell whose encoder runs in `precision`."""
    update_s = _update_s(cell.arch, cell.env) / (ARCH[cell.arch].bf16_speedup if precision == "bf16" else 1.0)
    b = budget(profile, cell.env)
    return b["env_steps"] * (EST_STEP_S + b["utd"] * update_s * EST_SHARED_CORES)


def _train_cpu_s(cell, profile, measured=None):
    """CPU seconds to train one trainable cell (rma: phase 2 only; its Oracle is a cell): the
    measured time of such cells where there is one (measured_train_s), else the cost model."""
    if measured and (cell.env, cell.arch) in measured:
        return measured[cell.env, cell.arch]
    if ARCH[cell.arch].phase2:
        cfg = TrainConfig.for_cell(cell, profile)
        return cfg.rma_rounds * cfg.rma_episodes * cfg.rma_max_steps * EST_RMA_STEP_S
    return _sac_model_s(cell, profile, default_precision(cell.arch))


def as_if_default_precision(cell, profile, seconds, precision):
    """`seconds` a SAC cell took in `precision`, scaled by the cost model's ratio to what it would
    take in this machine's default precision (DMAP: bf16 ~0.57x fp32 on Walker); as it is where
    the two are the same, or for a cell not trained by SAC (RMA phase 2, DMAP-ne)."""
    here = default_precision(cell.arch)
    if precision == here or not ARCH[cell.arch].trainable or ARCH[cell.arch].phase2:
        return seconds
    return seconds * _sac_model_s(cell, profile, here) / _sac_model_s(cell, profile, precision)


def last_curve_row(d):
    """The last row of the cell directory d's curve.csv; None for a curve being replaced, not yet
    written or empty."""
    try:
        return read_curve(Artifacts.files(d).curve)[-1]
    except (DmapError, IndexError):
        return None


def stopped_run(artifacts, cell, profile):
    """The cell's checkpoint.pt (or warmstart.pt) as `train` under `profile` would take it:
    (share, None) where it resumes, the share (0..1) of the training done being the last curve row
    against the budget (SAC's env steps, RMA phase 2's rounds); (0, why) where it refuses it
    (another config, e.g. a checkpoint of another profile: Artifacts.status); (0, None) without one."""
    d, files = artifacts.dir(cell), Artifacts.files(artifacts.dir(cell))
    if not (files.checkpoint.exists() or files.warmstart.exists()):
        return 0.0, None
    try:
        cfg = config_to_train(artifacts, cell, profile, log=lambda *_: None)   # the precision it started with
        if artifacts.status(cfg) not in ("resume", "warm"):
            return 0.0, None
    except DmapError as e:
        return 0.0, str(e)
    row = last_curve_row(d)
    if row is None:
        return 0.0, None
    done = (row["round"] + 1) / cfg.rma_rounds if "round" in row.dtype.names else row["env_step"] / cfg.env_steps
    return float(np.clip(done, 0.0, 1.0)), None


def last_switch_step(d):
    """The env step at which the stopped run in cell directory d last went on in another precision
    or conv (how_switches of its checkpoint's segments), 0 where it never did."""
    files = Artifacts.files(d)
    with contextlib.suppress(DmapError, OSError, KeyError, TypeError):
        switches = how_switches(_torch_load(files.checkpoint if files.checkpoint.exists() else files.warmstart,
                                            peek=True)["run"]["code"])
        return switches[-1]["from_env_step"] if len(switches) > 1 else 0
    return 0


def own_pace_s(d):
    """(wall seconds per env step, last env step) of the SAC run in cell directory d, over the
    stretches between curve rows in which it updated throughout (the CPUs it has run on; not the
    env-only steps up to learning_starts or a warm start's refill), since it last switched
    precision or conv where it has a stretch since (it goes on as it runs now); None for RMA
    phase 2 (its curve keeps no wall time) or before such a stretch."""
    try:
        curve = read_curve(Artifacts.files(d).curve)
    except DmapError:
        return None
    if "wall_s" not in curve.dtype.names or len(curve) < 2:
        return None
    dt, steps = np.diff(curve["wall_s"]), np.diff(curve["env_step"])
    updates = curve["updates"]
    updating = (updates[:-1] > 0) & (np.diff(updates) > 0) & (dt > 0) & (steps > 0)
    if (since := updating & (curve["env_step"][:-1] >= last_switch_step(d))).any():
        updating = since
    if not updating.any():
        return None
    return float(dt[updating].sum() / steps[updating].sum()), int(curve["env_step"][-1])


def measured_train_s(artifacts, profile):
    """{(env, arch): seconds to train a cell of that kind, one thread, two trainers on a 2-core
    machine}: the median wall time of the cells of `profile` trained under artifacts (meta.json);
    for a kind with none trained yet, the median over its stopped runs of their own pace
    (own_pace_s) times the budget's env steps. Each is scaled to this machine's default precision
    (as_if_default_precision), a run that switched precision part by part (wall_s_per_precision):
    a bf16 DMAP cell's hours say little of an fp32 one's. Only the archs that train (not dmap-ne)."""
    times, paced = {}, {}
    for d in artifacts.cell_dirs():
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, DmapError):
            cell = Artifacts.cell_at(d)
            if not ARCH[cell.arch].trainable:   # dmap-ne: its DMAP cell is what trains
                continue
            meta = artifacts.meta(cell, profile)   # a pilot of another budget does not count
            ran = artifacts.how_it_ran(cell).get("precision", "fp32")
            if meta is not None and meta["wall_s"] > 0:
                split = wall_s_per_precision(d, meta, ran)
                times.setdefault((cell.env, cell.arch), []).append(
                    sum(as_if_default_precision(cell, profile, s, p) for p, s in split.items()))
            elif meta is None and stopped_run(artifacts, cell, profile)[0] > 0 and (pace := own_pace_s(d)):
                paced.setdefault((cell.env, cell.arch), []).append(as_if_default_precision(
                    cell, profile, pace[0] * TrainConfig.for_cell(cell, profile).env_steps, ran))
    return {key: float(np.median(v)) for key, v in (paced | times).items()}


def own_pace_left_s(d, env_steps):
    """Wall seconds a stopped SAC run in cell directory d has left to `env_steps` at its own pace
    (own_pace_s); None where its curve gives no pace."""
    if (pace := own_pace_s(d)) is None:
        return None
    return pace[0] * max(env_steps - pace[1], 0)


def left_to_train_s(artifacts, cell, profile, measured=None):
    """CPU seconds the cell has still to train: a stopped run that `train` resumes, at its own
    pace (own_pace_left_s; the cost model under-prices an fp32 DMAP cell ~2x) or, where its curve
    cannot say, for the share it has left; else all of it (_train_cpu_s)."""
    done, _ = stopped_run(artifacts, cell, profile)
    if done <= 0:
        return _train_cpu_s(cell, profile, measured)
    own = own_pace_left_s(artifacts.dir(cell), TrainConfig.for_cell(cell, profile).env_steps)
    return own if own is not None else _train_cpu_s(cell, profile, measured) * (1 - done)


def estimate_cpu_s(cells, profile, n_bodies=TESTSET_SIZE, trained=lambda cell: False, measured=None,
                   left=None):
    """Rough CPU seconds to fill `cells`: evaluate each, and train the weights each one reads
    (dmap-ne: its dmap cell) and needs (rma: its Oracle), each such cell once and only where
    `trained(cell)` says it is not trained yet; a cell's training costs `left(cell)` (for what a
    stopped run has left: left_to_train_s), else all of it; `measured`: measured_train_s()."""
    eval_s = len(SIGMAS_TEST) * n_bodies * MAX_EPISODE_STEPS * EST_EVAL_STEP_S   # worst case: no falls
    to_train = {t for c in cells for t in c.trains}
    left = left or (lambda c: _train_cpu_s(c, profile, measured))
    return len(cells) * eval_s + sum(left(c) for c in to_train if not trained(c))


def fill_cell(artifacts, cell, profile, n_bodies, train_missing=True, testset="ours", log=lambda *_: None):
    """Train the cell if asked and needed (dmap-ne: its dmap cell), then evaluate it on `testset`."""
    if train_missing and artifacts.trained(cell, profile) is None:   # a trained cell is evaluated as it is
        train(config_to_train(artifacts, cell.source, profile, log=log), artifacts.root, device="cpu", threads=1,
              progress=False, log=log)
    evaluate_cell(artifacts.root, cell, n_bodies=n_bodies, log=log, testset=testset)


def _fill_cell_task(args):
    """Pool worker: one cell, args = (root, cell, profile, n_bodies, train_missing, testset); its
    error comes back as text, so the other cells go on. A signal (training checkpoints first)
    comes back as Interrupted, which stops the grid."""
    torch.set_num_threads(1)
    # outside the training loop (which installs its own handlers) a signal stops the cell at once;
    # a forked worker would otherwise keep the driver's handler and finish the cell
    try:
        with _stopped_by_signals(args[1].label):
            fill_cell(Artifacts(args[0]), *args[1:])
        return None
    except Interrupted:
        raise
    except Exception as e:  # noqa: BLE001  (any failure of one cell is reported with its key)
        return f"{type(e).__name__}: {e}"


def _outcome(fn, *args):
    """fn(*args): None or an error text; an Interrupted (a signal) is returned, not raised, and
    a worker that died (killed, out of memory) is that cell's error."""
    from concurrent.futures.process import BrokenProcessPool
    try:
        return fn(*args)
    except Interrupted as e:
        return e
    except BrokenProcessPool as e:
        return f"BrokenProcessPool: its worker process died ({e})"


def _local_map(tasks, jobs, stop, no_fork_while=contextlib.nullcontext()):
    """(task, None | error text | Interrupted) as cells finish, in `jobs` forked processes (in this
    one when jobs = 1), forked only while holding `no_fork_while` (a lock of another thread).
    Once stop["signal"] is set no queued cell starts; stop["workers"] lists the pool's
    processes, for the driver to pass a signal on."""
    if jobs == 1 or len(tasks) <= 1:
        for t in tasks:
            if stop["signal"] is None:
                yield t, _outcome(_fill_cell_task, t)
        return
    import concurrent.futures
    queued, running = list(tasks), {}
    with _process_pool(min(jobs, len(tasks))) as pool:
        try:
            while queued or running:
                # submit only what can run now: a pool would start ~2 x jobs + 1 queued cells at once,
                # and those would miss a signal that came before they began
                while queued and len(running) < jobs and stop["signal"] is None:
                    task = queued.pop(0)
                    with no_fork_while:   # the pool forks its workers in submit
                        running[pool.submit(_fill_cell_task, task)] = task
                stop["workers"] = [p.pid for p in pool._processes.values()]
                if not running:
                    return
                finished, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
                for future in finished:
                    yield running.pop(future), _outcome(future.result)
        finally:
            stop["workers"] = []
            pool.shutdown(cancel_futures=True)


def _ray_cell(dmap_root, task):
    """A Ray task: import dmap.py from its path (the same on every node) and fill one cell."""
    import sys as _sys
    _sys.path.insert(0, dmap_root)
    import dmap as _dmap
    _dmap.init_process(env_worker_start="forkserver")
    return _dmap._fill_cell_task(task)


RAY_STOP_GRACE_S = 60   # how long a stopped Ray grid waits for its running cells to checkpoint


def _ray_map(tasks, cpus_per_cell, stop):
    """(task, error) as cells finish, one Ray task per cell; a killed worker is a failed cell.
    Once stop["signal"] is set, the tasks not finished are cancelled."""
    import ray
    remote = ray.remote(num_cpus=cpus_per_cell, max_retries=0)(_ray_cell)
    refs = {remote.remote(str(ROOT), t): t for t in tasks}
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        if stop["signal"] is not None:
            # ray.cancel runs a running task's Python SIGINT handler (_thread.interrupt_main): its cell
            # checkpoints and raises Interrupted; give those a minute to do so (queued tasks just go)
            for ref in pending:
                ray.cancel(ref)
            ended, _ = ray.wait(pending, num_returns=len(pending), timeout=RAY_STOP_GRACE_S)
            for ref in ended:
                with contextlib.suppress(Exception):
                    ray.get(ref)
                root, cell = refs[ref][:2]
                if Artifacts.files(Artifacts(root).dir(cell.source)).checkpoint.exists():
                    yield refs[ref], Interrupted("stopped", stop["signal"])
            return
        if not ready:
            continue
        try:
            error = ray.get(ready[0])
        except Exception as e:  # noqa: BLE001  (RayTaskError, WorkerCrashedError, ...)
            error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        yield refs[ready[0]], error


def start_ray(address):
    """Connect to a Ray cluster (an address, or 'auto'), or start a local one (None / 'local')."""
    try:
        import ray
    except ImportError:
        raise DmapError("--executor ray needs Ray: pip install -r requirements-ray.txt") from None
    if not ray.is_initialized():
        ray.init(address=None if address in (None, "local") else address, include_dashboard=False,
                 log_to_driver=False)
    return ray


PROGRESS_EVERY_S = 600   # how often a grid logs the cells being trained (a DMAP cell takes hours)


def training_progress(d, cfg):
    """A run's last curve row against its config, in words: SAC's env steps, return and speed, or
    RMA phase 2's round and student return; None before its first row."""
    row = last_curve_row(d)
    if row is None:
        return None
    if "round" in row.dtype.names:   # rounds count from 0
        return (f"RMA phase 2 round {row['round'] + 1:.0f} of {cfg.rma_rounds}, {row['samples']:,.0f} samples, "
                f"student return {row['student_return']:.0f}")
    return (f"{row['env_step']:,.0f} of {cfg.env_steps:,} env steps, {row['updates']:,.0f} updates, "
            f"{row['wall_s'] / 3600:.1f} h; training return {row['train_return']:.0f}, {row['train_speed']:.2f} m/s")


CELL_COLUMNS = ("cell", "state", "profile", "env_steps", "updates", "wall_s", "cpu", "precision", "conv", "evaluated")


def _evaluated_on(artifacts, cell, policy_sha256):
    """The test sets and test σ of cell's eval files that count (intact, of the policy it holds):
    "ours: 0.1, 0.3, 0.5, 0.7; paper (5 bodies): 0.3", or "no"."""
    found = {}
    for _, key in Artifacts.eval_files(artifacts.dir(cell)):
        if key is not None and artifacts.evaluated(cell, *key, policy_sha256) is not None:
            test_sigma, n, testset = key
            found.setdefault((testset, n), []).append(test_sigma)
    order = sorted(found, key=lambda k: (TESTSETS.index(k[0]), -k[1]))   # ours first, full sets first
    return "; ".join(testset + ("" if n == TESTSET_SIZE else f" ({n} bodies)") + ": "
                     + ", ".join(f"{t:g}" for t in sorted(found[testset, n])) for testset, n in order) or "no"


def _trained_row(artifacts, cell, meta):
    """cell_rows' values of a trained cell (dmap-ne: its DMAP cell's training), from meta.json."""
    source = cell.source
    how = artifacts.how_it_ran(source)
    ran_on = [m for m in (meta.get("started_on"), *(r.get("machine") for r in meta.get("resumes", ())),
                          meta.get("machine")) if m]
    cpu = (" then ".join(k for k, _ in itertools.groupby(f"{m['cpu_model']}, {m['torch_cpu_capability']}"
                                                       for m in ran_on)) if ran_on
           else "not recorded" + ("; native bf16" if how.get("precision") == "bf16" else ""))
    switches = meta.get("how_it_ran", ())

    def history(k):   # "fp32 then bf16 (from 720,000)" for a run that switched
        parts = [f"{h[k]}" + (f" (from {h['from_env_step']:,})" if i else "") for i, h in enumerate(switches)
                 if i == 0 or h.get(k) != switches[i - 1].get(k)]
        return " then ".join(parts) if len(parts) > 1 else how.get(k)
    return {"state": "trained" + (f" ({ARCH[source.arch].label}'s weights)" if source != cell else ""),
            "profile": meta.get("profile"), "env_steps": meta["env_steps"], "updates": meta["updates"],
            "wall_s": meta["wall_s"], "cpu": cpu, "precision": history("precision"), "conv": history("conv"),
            "evaluated": _evaluated_on(artifacts, cell, meta["policy_sha256"])}


def _run_so_far(artifacts, cell):
    """cell_rows' values of a cell with no finished run: broken (why), training now or stopped
    (how far its curve got: SAC's env steps and updates, RMA phase 2's round; a run with only its
    warmstart.pt, e.g. a clone of the repository, says it goes on from that), or not trained (a
    curve whose checkpoint.pt is gone, e.g. left by a copy that does not carry ignored files, is
    named: its run starts over)."""
    d = artifacts.dir(cell.source)
    if problem := artifacts.problem(cell):
        return {"state": "broken: " + problem}
    files = Artifacts.files(d)
    warm_only = files.warmstart.exists() and not files.checkpoint.exists()
    checkpoint, now = files.checkpoint.exists() or files.warmstart.exists(), artifacts.training_now(cell.source)
    if not checkpoint and not now and files.curve.exists():
        return {"state": "not trained: a curve without its checkpoint.pt; its train command starts over"}
    curve = last_curve_row(d) if checkpoint else None
    values = {}
    if curve is None:
        so_far = "its curve unreadable or not begun" if checkpoint else None
    elif "round" in curve.dtype.names:   # RMA phase 2: rounds count from 0
        so_far = f"RMA phase 2 round {curve['round'] + 1:.0f}"
    else:
        so_far = f"{curve['env_step']:,.0f} env steps in its curve"
        values = {"env_steps": int(curve["env_step"]), "updates": int(curve["updates"]),
                  "wall_s": float(curve["wall_s"])}
    with contextlib.suppress(DmapError, OSError, KeyError, TypeError):   # how the run runs, where it can be read
        if checkpoint and (stored := artifacts.run_config(cell.source)) is not None:
            values |= {"profile": stored.get("profile")} | artifacts.how_it_ran(cell.source)
            budget_steps = TrainConfig.for_cell(cell.source, stored["profile"]).env_steps   # what train resumes to
            if "env_steps" in values and (left := own_pace_left_s(d, budget_steps)) is not None:
                so_far += f", about {left / 3600:.1f} h of a core left at its pace"
    if now:
        return values | {"state": "training now" + (f": {so_far}" if so_far else "")}
    how = Artifacts.GOES_ON_WARM if warm_only else "resumes it"
    return values | {"state": f"stopped: {so_far}; its train command {how}" if so_far else "not trained"}


def cell_rows(artifacts):
    """Every cell under artifacts, a dict of CELL_COLUMNS each: how it was trained (from its
    meta.json; a run in progress or stopped: from the last row of its curve), and the test sets
    and test σ it is evaluated on (by the policy it now holds). What a README's cost table and a
    user's "how far is my grid" both read; None where a value does not apply."""
    rows = []
    for d in artifacts.cell_dirs():
        row = dict.fromkeys(CELL_COLUMNS) | {"cell": d.relative_to(artifacts.root).as_posix()}
        try:
            cell = Artifacts.cell_at(d)
        except DmapError as e:   # a stray folder is named, as verify names it
            rows.append(row | {"state": f"broken: {e}"})
            continue
        meta = artifacts.meta(cell.source)
        rows.append(row | (_trained_row(artifacts, cell, meta) if meta else _run_so_far(artifacts, cell)))
    return rows


def render_cells(rows, fmt):
    """cell_rows() as CSV (numbers as numbers, wall_s in seconds) or as a Markdown table."""
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.DictWriter(buf, CELL_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
        return buf.getvalue()

    def md(r):
        steps = "" if r["env_steps"] is None else f"{r['env_steps']:,} / {r['updates']:,}"
        wall = "" if r["wall_s"] is None else f"{r['wall_s'] / 3600:.2f} h"
        how = ", ".join(v for v in (r["precision"], r["conv"]) if v)
        return [r["cell"], r["state"], r["profile"] or "", steps, wall, r["cpu"] or "", how, r["evaluated"] or ""]
    return "\n".join(md_lines(["cell", "state", "profile", "env steps / updates", "wall time", "CPU",
                               "precision, conv", "evaluated"], [md(r) for r in rows])) + "\n"


@contextlib.contextmanager
def _heartbeat(artifacts, cells, profile, log, every):
    """Every `every` s, one line per cell whose curve grew since the last line: a grid's cells
    train for hours without a word otherwise. A thread in the driver that only reads files. It
    yields the lock it holds while it reads and prints, for the driver to hold while it forks: a
    child forked while this thread holds stdout's lock would hang on its first print."""
    import threading
    done, busy = threading.Event(), threading.Lock()
    # what filling the cells trains: dmap-ne's DMAP cell, RMA's Oracle cell too, each once
    trained = list(dict.fromkeys(t for c in cells for t in c.trains))

    def beat_once(since):
        for c in trained:
            d = artifacts.dir(c)
            with contextlib.suppress(OSError):
                if Artifacts.files(d).curve.stat().st_mtime >= since and (
                        p := training_progress(d, TrainConfig.for_cell(c, profile))):
                    log(f"  {c.label}: {p}")

    def beat():
        since = time.time()
        while not done.wait(every):
            with busy:
                beat_once(since)
            since = time.time()
    thread = threading.Thread(target=beat, name="grid-heartbeat", daemon=True)
    thread.start()
    try:
        yield busy
    finally:
        done.set()
        thread.join()


def grid_waves(artifacts, cells, profile, n_bodies, train_missing):
    """The cells in two waves (RMA and DMAP-ne read the Oracle and DMAP cells, so they come
    second), each longest first, so that the last cells to finish are short: a cell's time is
    reproduce's estimate, from the measured wall times of trained cells where there are some and
    counting only what it still has to train."""
    measured = measured_train_s(artifacts, profile)
    trained = (lambda c: artifacts.trained(c, profile) is not None) if train_missing else (lambda c: True)
    # cached: a dmap cell is priced again for its dmap-ne cell
    left = functools.cache(functools.partial(left_to_train_s, artifacts, profile=profile, measured=measured))
    cost = {c: estimate_cpu_s([c], profile, n_bodies, trained, measured, left) for c in cells}
    return [sorted((c for c in cells if (c.trains != (c,)) == second), key=lambda c: -cost[c])
            for second in (False, True)]


def run_grid(artifacts, cells, profile, n_bodies, jobs, train_missing, log=print, executor="local",
             cpus_per_cell=1, testset="ours"):
    """Fill the cells (train + eval, or eval only); {cell: error} of the ones that failed.

    executor "local": `jobs` processes here; "ray": one Ray task per cell (start_ray first),
    in grid_waves' order."""
    check_positive("jobs", jobs)
    cells = [c if isinstance(c, Cell) else Cell(*c) for c in cells]
    waves = grid_waves(artifacts, cells, profile, n_bodies, train_missing)
    failed, done, total, stopped = {}, 0, len(cells), []
    with _stop_signals() as stop, _progress(True, total, "cells") as bar, \
            _heartbeat(artifacts, cells, profile, log, PROGRESS_EVERY_S) as no_fork_while:
        for wave in waves:
            # a task crosses processes (and Ray nodes) as plain data: the root's path
            tasks = [(artifacts.root, c, profile, n_bodies, train_missing, testset) for c in wave]
            outcomes = _ray_map(tasks, cpus_per_cell, stop) if executor == "ray" else \
                _local_map(tasks, jobs, stop, no_fork_while)
            for task, error in outcomes:
                if isinstance(error, Interrupted):
                    stop["signal"] = stop["signal"] or error.signum
                    stopped.append(task[1])
                    continue
                done += 1
                if error is not None:
                    failed[task[1]] = error
                log(f"[{done}/{total}] {task[1].label}: {'FAILED: ' + error if error else 'done'} "
                    f"({done - len(failed)} done, {len(failed)} failed, {total - done} running or queued)")
                if bar is not None:
                    bar.update(1)
            if stop["signal"] is not None:
                raise Interrupted(f"grid stopped by signal {stop['signal']}: {done - len(failed)} cells done, "
                                  f"{len(stopped)} stopped mid-cell ({', '.join(c.label for c in stopped) or '-'}; training resumes "
                                  f"from its checkpoint), "
                                  f"{total - done - len(stopped)} not started; rerun the same command to resume",
                                  stop["signal"])
    return failed


# =============================================================================================
# 11. The authors' release
# Owns the import of the authors' test bodies and per-body returns (amathislab/dmap), and
# reading them back for the tables. Uses sections 1-3.
# =============================================================================================

# amathislab/dmap (MIT) ships each test body as an MJCF, pybullet_m/xmls/<env>/
# test_sigma_between_0_0<k>/<env>_perturbed_<i>.xml, built from the same stock MJCF as ours, and
# the return of every test body under data/<env>/performance/<name>.json, keyed by test set, in
# body order i. `import-paper` reads a checkout of it into artifacts/ (facts only, no code).
AUTHORS_REPO = "amathislab/dmap"
AUTHORS_ENVS = ("ant", "half_cheetah", "walker", "hopper")   # the paper's bodies; a body added to ENV is not there
PAPER_RETURNS = ROOT / "artifacts" / "paper" / "returns.json"
# Their file names' arch token -> ours (the names put env and arch in either order).
AUTHORS_ARCHS = {arch.replace("-", "_"): arch for arch in ARCH}
AUTHORS_FILE = re.compile(rf"(?:({'|'.join(AUTHORS_ENVS)})_)?({'|'.join(AUTHORS_ARCHS)})(?:_({'|'.join(AUTHORS_ENVS)}))?"
                          r"_sigma_0(\d)_seed_(\d+)\.json")


def authors_folder(test_sigma):
    return f"test_sigma_between_0_0{round(test_sigma * 10)}"


def _segment_length(geom):
    """What a length parameter scales: a capsule's fromto span, or (HalfCheetah) its half-length."""
    if geom.get("fromto") is not None:
        v = _vec(geom.get("fromto"))
        return float(np.linalg.norm(v[3:] - v[:3]))
    return float(_vec(geom.get("size"))[1])


def authors_body(env_name, xml_text):
    """(p in its EnvSpec.morphology order, the largest spread within one parameter) of one authors' body:
    each parameter's ratio to the stock geom, minus 1 (radius for thickness, segment length for
    length), averaged over the geoms it drives; the spread says they agree."""
    ours = {g.get("name"): g for g in ET.fromstring(xml_text).iter("geom")}
    stock = {g.get("name"): g for g in _stock_tree(env_name).getroot().iter("geom")}
    p, spread = [], 0.0
    for _, kind, names in ENV[env_name].morphology:
        measure = (lambda g: _vec(g.get("size"))[0]) if kind == "thickness" else _segment_length
        values = [measure(ours[n]) / measure(stock[n]) - 1.0 for n in names]
        p.append(float(np.mean(values)))
        spread = max(spread, max(values) - min(values))
    return np.array(p), spread


def _canonical_sha256(data):
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def import_authors(repo_dir, commit, log=print):
    """Their 4 x 4 test sets into artifacts/testsets/paper/ and their per-body returns into
    PAPER_RETURNS, each with its provenance (repository, commit, path) and checksum."""
    repo_dir = Path(repo_dir)
    for env_name in AUTHORS_ENVS:
        for sigma in SIGMAS_TEST:
            folder = Path("pybullet_m/xmls") / env_name / authors_folder(sigma)
            read = [authors_body(env_name, (repo_dir / folder / f"{env_name}_perturbed_{i}.xml").read_text())
                    for i in range(TESTSET_SIZE)]
            spread = max(s for _, s in read)
            if spread > 1e-9:
                raise DmapError(f"{folder}: the geoms of one parameter disagree by {spread:.2g}")
            bodies = (np.round(np.array([p for p, _ in read]), 6) + 0.0).tolist()   # + 0.0: no -0.0
            write_atomic(testset_path(env_name, sigma, "paper"), testset_text(env_name, sigma, bodies, {
                "source": {"repository": AUTHORS_REPO, "commit": commit, "path": str(folder)}}))
            log(f"{testset_path(env_name, sigma, 'paper').relative_to(ROOT)}: {len(bodies)} bodies")
    envs, seeds = {}, {}
    for env_name in AUTHORS_ENVS:
        folder = repo_dir / "data" / env_name / "performance"
        for path in sorted(folder.glob("*.json")):
            match = AUTHORS_FILE.fullmatch(path.name)
            if match is None or env_name not in match.group(1, 3):
                raise DmapError(f"{path}: not a performance file of {env_name}")
            arch, train, seed = AUTHORS_ARCHS[match[2]], f"0.{match[4]}", int(match[5])
            (run,) = json.loads(path.read_text()).values()   # one run per file
            cell = envs.setdefault(env_name, {}).setdefault(arch, {}).setdefault(train, {})
            for test_sigma in SIGMAS_TEST:
                returns = run["results"][authors_folder(test_sigma)]
                cell.setdefault(str(test_sigma), {})[seed] = np.round(returns, 3).tolist()
    for env_name, archs in envs.items():   # seeds in ascending order, listed (Ant Oracle 0.5 has no seed 2)
        for arch, trains in archs.items():
            for train, tests in trains.items():
                seeds.setdefault(env_name, {}).setdefault(arch, {})[train] = ids = sorted(tests["0.1"])
                for test, by_seed in tests.items():
                    tests[test] = [by_seed[k] for k in ids]
    data = {"source": {"repository": AUTHORS_REPO, "commit": commit, "path": "data/<env>/performance"},
            "seeds": seeds, "envs": envs}
    write_atomic(PAPER_RETURNS, json.dumps(data | {"sha256": _canonical_sha256(data)}, separators=(",", ":")) + "\n")
    log(f"{PAPER_RETURNS.relative_to(ROOT)}: {sum(len(t) for a in envs.values() for t in a.values())} "
        f"(env, arch, train σ) cells of per-body returns")


@functools.cache
def paper_returns():
    """{(env, arch, train sigma, test sigma): {seed: per-body returns}} of the authors' release,
    checked against its checksum."""
    try:
        data = json.loads(PAPER_RETURNS.read_text())
        ok = data.pop("sha256") == _canonical_sha256(data)
    except (OSError, ValueError, KeyError) as e:
        raise DmapError(f"{PAPER_RETURNS} is missing or corrupt ({e}): restore it with "
                        "`git checkout -- artifacts/paper`") from None
    if not ok:
        raise DmapError(f"{PAPER_RETURNS} fails its checksum: restore it with `git checkout -- artifacts/paper`")
    return {(e, a, float(train), float(test)): dict(zip(data["seeds"][e][a][train], map(np.asarray, runs)))
            for e, archs in data["envs"].items() for a, trains in archs.items()
            for train, tests in trains.items() for test, runs in tests.items()}


# =============================================================================================
# 12. Tables
# Owns the paper's values and bold marks (as data), every paper table as Markdown, LaTeX and CSV
# (a cell without results shown missing), and reproduce_grid (a grid filled, then tabled); uses sections 1-11.
# =============================================================================================

# --- The paper's values: its tables' means ± SEM and its bold marks, as data -------------------
# The paper's published mean ± SEM (its Tables 1-8), typed in once as data for --compare-paper.
# One row per (env, train sigma, test sigma); the columns are named by the header row, in the
# paper's order.
PAPER_RESULTS = """
env        train test     rma      dmap   dmap-ne       tcn    oracle    simple
ant          0.1 0.1   2138±16   2240±11   1966±18    932±45   2148±16   2164±17
ant          0.1 0.3   1124±26   1105±26   1004±22    479±26   1078±27   1034±28
ant          0.1 0.5    604±17    579±18    536±16    289±15    598±16    572±19
ant          0.1 0.7    145±30    129±30    139±28    162±16    154±30    169±26
ant          0.3 0.1    2103±6    2051±7    2015±6    238±12    2124±5   1671±20
ant          0.3 0.3   1700±17   1623±19   1542±19    251±11   1723±18   1270±20
ant          0.3 0.5    924±22    856±22    833±20     227±9    900±24    796±18
ant          0.3 0.7    306±32    228±33    230±32    185±12    261±30    283±28
ant          0.5 0.1    1667±5    1477±5    1347±7    692±30    1665±6    358±13
ant          0.5 0.3   1428±11   1280±11   1133±11    620±26   1454±11    444±14
ant          0.5 0.5    966±16    960±14    881±12    481±20    974±18    391±14
ant          0.5 0.7    409±27    504±22    364±31    273±21    479±21    236±20
half_cheetah 0.1 0.1   2197±16   2261±11   1493±15   2278±10   2203±17   1633±25
half_cheetah 0.1 0.3   1159±38   1369±38    877±36   1426±36    966±43    825±36
half_cheetah 0.1 0.5    216±49    374±52    137±46    475±51    100±48    208±41
half_cheetah 0.1 0.7   -307±45   -142±48   -205±44   -147±48   -375±44   -225±42
half_cheetah 0.3 0.1   1795±11    1900±9   1578±15    1719±8    1824±9   1704±11
half_cheetah 0.3 0.3   1402±27   1577±22   1132±29   1540±20   1469±24   1412±22
half_cheetah 0.3 0.5    822±42   1033±38    552±42   1117±35    892±43    787±40
half_cheetah 0.3 0.7    350±48    453±47    151±45    462±45    250±50    267±45
half_cheetah 0.5 0.1    748±23    816±12    718±18    466±33    834±17     601±7
half_cheetah 0.5 0.3    697±23    788±15    660±22    603±27    766±21     585±9
half_cheetah 0.5 0.5    595±26    669±23    507±29    553±27    668±24    482±19
half_cheetah 0.5 0.7    399±30    443±30    303±33    373±31    364±33    312±27
walker       0.1 0.1   1750±28   1229±24    337±16   1060±42   1780±26   1909±17
walker       0.1 0.3    877±37    666±25    283±15    504±31    622±34    900±37
walker       0.1 0.5    318±26    265±19    153±13    211±20    226±20    354±27
walker       0.1 0.7    165±20    140±15    114±12    113±14    106±14    165±19
walker       0.3 0.1    906±22     943±9    482±15    574±19   1028±21    846±12
walker       0.3 0.3    836±23    893±11    470±16    518±19    908±23    691±17
walker       0.3 0.5    487±23    518±20    239±14    342±18    491±24    388±18
walker       0.3 0.7    248±18    289±19    171±14    219±16    267±19    221±16
walker       0.5 0.1    746±13     949±7    533±17    702±16    783±14    468±12
walker       0.5 0.3    722±14    887±11    490±17    716±16    787±13    484±13
walker       0.5 0.5    579±17    743±15    341±17    584±18    625±17    397±14
walker       0.5 0.7    374±17    504±19    207±15    418±19    424±18    318±14
hopper       0.1 0.1   1859±19   1842±18    984±33   1762±16   1859±18   1807±25
hopper       0.1 0.3   1044±34    857±33    536±27    960±36    947±33    760±35
hopper       0.1 0.5    356±24    308±23    216±20    310±29    417±25    303±22
hopper       0.1 0.7    217±19    208±19    160±15    206±24    219±18    188±18
hopper       0.3 0.1   1683±16   1676±14    729±25   1591±12   1618±16    1351±9
hopper       0.3 0.3   1267±27   1316±24    748±23   1368±20   1296±26   1121±18
hopper       0.3 0.5    532±28    729±30    456±23    672±29    666±29    562±23
hopper       0.3 0.7    329±24    443±27    334±21    382±26    371±26    342±21
hopper       0.5 0.1   1169±13    1109±5    612±19    1272±8   1224±13    1002±7
hopper       0.5 0.3    961±18    1102±8    675±19   1161±14   1070±16   1036±12
hopper       0.5 0.5    730±21    953±15    482±20   1017±18    919±18    863±19
hopper       0.5 0.7    428±21    591±23    342±19    643±25    558±22    576±22
"""


# The paper's bold marks in its four two-arch tables (tab:oracle_adapt, tab:dmap_ablation,
# tab:simple_oracle, tab:tcn_dmap_iid): the arch a paired t-test found better at p < 0.001, or
# "-" for no significant difference. One row per (table, sigma), IID; a column per body, named
# by the header (the paper's bodies, whatever order ENV keeps and whatever bodies it adds).
PAPER_MARKS = """
table             sigma ant    half_cheetah walker hopper
tab:oracle_adapt  0.1  -       -       -       -
tab:oracle_adapt  0.3  -       oracle  oracle  -
tab:oracle_adapt  0.5  -       oracle  oracle  oracle
tab:dmap_ablation 0.1  dmap    dmap    dmap    dmap
tab:dmap_ablation 0.3  dmap    dmap    dmap    dmap
tab:dmap_ablation 0.5  dmap    dmap    dmap    dmap
tab:simple_oracle 0.1  -       oracle  simple  -
tab:simple_oracle 0.3  oracle  oracle  oracle  oracle
tab:simple_oracle 0.5  oracle  oracle  oracle  oracle
tab:tcn_dmap_iid  0.1  dmap    -       dmap    dmap
tab:tcn_dmap_iid  0.3  dmap    -       dmap    tcn
tab:tcn_dmap_iid  0.5  dmap    dmap    dmap    tcn
"""


def paper_marks():
    """{(table label, env, sigma): the arch the paper marks better, or None}."""
    out = {}
    header, *rows = PAPER_MARKS.strip().splitlines()
    for line in rows:
        label, sigma, *marks = line.split()
        for env_name, mark in zip(header.split()[2:], marks, strict=True):
            out[label, env_name, float(sigma)] = None if mark == "-" else mark
    return out


def paper_results():
    """{(env, train sigma, test sigma, arch): (mean, sem)} of the paper."""
    out = {}
    header, *rows = PAPER_RESULTS.strip().splitlines()
    archs = header.split()[3:]
    for line in rows:
        env_name, train_sigma, test_sigma, *cells = line.split()
        for arch, cell in zip(archs, cells, strict=True):
            mean, sem = cell.split("±")
            out[env_name, float(train_sigma), float(test_sigma), arch] = (float(mean), float(sem))
    return out


PAIRED_TEST_LINE = "Paired t-test over the test bodies, on per-body means over the seeds both arms have:"
MISSING = "—"
STANDING_SPEED, STANDING_MARK = 0.1, "†"   # median test-body speed (m/s) below which a cell stands
PAIR_TABLES = {  # label: (archs compared, caption)
    "tab:oracle_adapt": (("rma", "oracle"), "IID performance of RMA and Oracle, mean episode reward ± SEM."),
    "tab:dmap_ablation": (("dmap", "dmap-ne"), "IID performance of DMAP and non-encoding/ablated (ne) DMAP, "
                                               "mean episode reward ± SEM."),
    "tab:simple_oracle": (("simple", "oracle"), "IID performance of Simple and Oracle, mean episode reward "
                                                "± SEM on the held-out test bodies."),
    "tab:tcn_dmap_iid": (("tcn", "dmap"), "IID performance of TCN and DMAP, mean episode reward ± SEM."),
}
GRID_TABLES = {  # label: (train sigma or None for IID, caption)
    "tab:iid_performance": (None, "IID performance (train σ = test σ) for all architectures, environments "
                                  "and perturbation intensities, as mean ± SEM."),
    "tab:ood_sigma_01": (0.1, "OOD performance for all architectures (train σ 0.1), as mean ± SEM."),
    "tab:ood_sigma_03": (0.3, "OOD performance for all architectures (train σ 0.3), as mean ± SEM."),
    "tab:ood_sigma_05": (0.5, "OOD performance for all architectures (train σ 0.5), as mean ± SEM."),
}
TABLES = tuple(PAIR_TABLES) + tuple(GRID_TABLES)
FORMATS = ("md", "tex", "csv")


def tables_of(sigmas):
    """The tables a grid of these train σ fills: a train σ's OOD table is all — without it."""
    return [label for label in TABLES if GRID_TABLES.get(label, (None,))[0] in (None, *sigmas)]


def versus_paper(ours, theirs):
    """(mean per-body difference ours − paper, p of a paired t-test) on the same bodies, each
    side's returns first averaged over its own seeds."""
    from scipy.stats import ttest_rel
    a = np.mean(list(ours.values()), axis=0)
    b = np.mean(list(theirs.values()), axis=0)[:len(a)]
    return float(np.mean(a - b)), float(ttest_rel(a, b).pvalue) if len(a) > 1 else float("nan")


def median_speed(speeds, seeds=None):
    """The median test-body speed (m/s) over {seed: per-body speeds}, of `seeds` only when given;
    None where there are none (eval files from before speeds were kept)."""
    kept = [v for s, v in (speeds or {}).items() if seeds is None or s in seeds]
    return float(np.median(np.concatenate(kept))) if kept else None


def _cell(results, n_seeds, paper=None, speeds=None, paper_bodies=None):
    """One table cell as numbers: mean ± SEM of the returns over (seed, body) episodes, the median
    test-body speed (m/s), how many of the asked seeds it holds, the paper's (mean, SEM) and, on
    the paper's own bodies (paper_bodies: its per-body returns), "vs_paper": ours against its
    returns body by body (versus_paper); the numbers are None where missing. Each format writes
    it with cell_text()."""
    mean, sem = mean_sem(results) if results else (None, None)
    speed = median_speed(speeds) if results else None
    vs_paper = versus_paper(results, paper_bodies) if results and paper_bodies else None
    return {"mean": mean, "sem": sem, "speed": speed, "seeds": len(results), "of": n_seeds, "paper": paper,
            "vs_paper": vs_paper}


def speed_text(speed, unit="", mark=f" {STANDING_MARK}"):
    """A median test-body speed, "0.29", with unit, marked where it stands (below STANDING_SPEED):
    a return or a verdict between standing cells speaks of balance, not gaits. None: MISSING."""
    if speed is None:
        return MISSING
    return f"{round(speed, 2) + 0.0:.2f}{unit}" + (mark if speed < STANDING_SPEED else "")   # + 0.0: no "-0.00"


def cell_text(c, fmt="md"):
    """A table cell in words: "1123 ± 24, 0.05 m/s † (2/3 seeds) (paper 1316 ± 24)"; md and csv
    plain, tex with its numbers in math mode. Missing: —; one episode: no SEM."""
    tex = fmt == "tex"
    missing, pm_sign, thin, dagger = ("---", r"\pm", r"\,", r"$^{\dagger}$") if tex else (MISSING, "±", " ", f" {STANDING_MARK}")

    def pm(mean, sem):
        text = f"{mean:.0f} {pm_sign} " + (f"{sem:.0f}" if math.isfinite(sem) else (r"\text{---}" if tex else MISSING))
        return f"${text}$" if tex else text

    if c["mean"] is None:
        text = missing
    else:
        text = pm(c["mean"], c["sem"])
        text += f", speed {missing}" if c["speed"] is None else ", " + speed_text(c["speed"], f"{thin}m/s", dagger)
        if c["seeds"] != c["of"]:
            text += f" ({c['seeds']}/{c['of']} seeds)"
    if c.get("vs_paper") is not None:
        diff, p = c["vs_paper"]
        minus = "$-$" if tex else "−"
        return f"{text} (paper {pm(*c['paper'])}; ours {minus} paper {diff:+.0f} per body, p {p:.2g})"
    return text if c["paper"] is None else f"{text} (paper {pm(*c['paper'])})"


def _budget_words(profile, envs):
    """'1,000,000 env steps and 247,500 gradient updates per cell, UTD 0.25', with the bodies
    whose budget differs (EnvSpec.env_steps) named after it."""
    def words(b):
        return f"{b['env_steps']:,} env steps and {round((b['env_steps'] - b['learning_starts']) * b['utd']):,}"
    budgets = {e: budget(profile, e) for e in envs}
    base = budgets[envs[0]] if len({str(b) for b in budgets.values()}) == 1 else PROFILES[profile]
    own = [f"{ENV[e].label} {words(b)}" for e, b in budgets.items() if b != base]
    return f"{words(base)} gradient updates per cell" + "".join(f"; {o}" for o in own) + f", UTD {base['utd']}"


NEAR_PAPER = 0.10   # a cell "near the paper's": its mean within 10 % of the paper's mean


def near_paper(rows):
    """(cells within NEAR_PAPER of the paper's mean, cells that have both a result and a paper value)."""
    pairs = [(c["mean"], c["paper"][0]) for _, *cells in rows for c, _ in cells
             if c["mean"] is not None and c["paper"] is not None]
    return sum(abs(ours - paper) <= NEAR_PAPER * abs(paper) for ours, paper in pairs), len(pairs)


def verdict(archs, paper_mark, diff, p, n):
    """One two-arch comparison against the paper's bold mark: {"paper", "ours": the arch a paired
    t-test finds better at p < P_BOLD, or None for no difference; "agreement": agree, disagree or
    untested (no paired cells); "diff", "p", "n"; "direction": where the paper has a winner,
    "same" if our difference favours it (at any p), else "opposite"}."""
    ours = (archs[int(diff > 0)] if p < P_BOLD else None) if n else None
    agreement = "untested" if not n else "agree" if ours == paper_mark else "disagree"
    # where the paper has a winner: does our difference point its way, significant or not
    direction = None if not n or paper_mark is None else "same" if archs[int(diff > 0)] == paper_mark else "opposite"
    return {"paper": paper_mark, "ours": ours, "agreement": agreement, "diff": diff, "p": p, "n": n,
            "archs": archs, "direction": direction}


def _caption_tail(paired, profile, envs, n_seeds, n_bodies, testset, compare_paper):
    """What every table's caption says after its own words: the budget, the seeds and bodies,
    what bold, m/s and the standing mark mean, and which bodies and paper values it shows."""
    return (f" Profile `{profile}` ({_budget_words(profile, envs)}), {n_seeds} seed(s) x {n_bodies} test bodies per cell"
            + (f"; bold: paired t-test p < {P_BOLD:g}. " if paired else ". ")
            + f"m/s: the median forward speed of the test bodies; {STANDING_MARK}: standing, a median "
            f"below {STANDING_SPEED} m/s (a return near 900 over 1000 steps is a body that stands still)."
            + (" Test bodies: the paper's own (the authors' release), where our bodies are "
               "built from their perturbation vectors." if testset == "paper" else "")
            + (" In parentheses: the paper's value" + (", and ours − the paper's per body, with the p of "
               "a paired t-test over the bodies." if testset == "paper" else ".") if compare_paper else ""))


def build_table(label, artifacts, envs, sigmas, seeds, profile, n_bodies=TESTSET_SIZE, compare_paper=False,
                testset="ours"):
    """A table as {"label", "caption", "header", "rows"}; a row is its label, then (_cell(), bold)
    pairs; pair tables add "tests", their paired t-tests in words. On the paper's bodies
    (testset "paper"), compare_paper also compares every cell with the paper body by body."""
    seeds = list(seeds)
    paper = paper_results() if compare_paper else {}
    bodies = paper_returns() if compare_paper and testset == "paper" else {}
    caption_tail = _caption_tail(label in PAIR_TABLES, profile, envs, len(seeds), n_bodies, testset, compare_paper)

    @functools.cache   # a pair table's test, its cells and its verdict read the same eval files
    def results(e, a, trained, tested, field="returns"):
        return artifacts.results(Point(e, a, trained), seeds, tested, n_bodies, profile, field, testset)

    def cell(e, a, trained, tested):
        return _cell(results(e, a, trained, tested), len(seeds), paper.get((e, trained, tested, a)),
                     results(e, a, trained, tested, "speeds"), bodies.get((e, a, trained, tested)))
    if label in PAIR_TABLES:
        archs, caption = PAIR_TABLES[label]
        header = ["σ"] + [f"{ENV[e].label} {ARCH[a].label}" for e in envs for a in archs]
        rows, tests, verdicts = [], [], []
        marks = paper_marks() if compare_paper else {}
        for sigma in sigmas:
            row = [(f"σ = {sigma}", False)]
            for e in envs:
                res = [results(e, a, sigma, sigma) for a in archs]
                diff, p, n = paired_test(*res) if all(res) else (float("nan"), float("nan"), 0)
                best = int(diff > 0)   # the arm the test favours (its seeds may be fewer than a cell's)
                cells = [cell(e, a, sigma, sigma) for a in archs]
                row += [(c, p < P_BOLD and i == best) for i, c in enumerate(cells)]
                if n:
                    tests.append(f"{ENV[e].label} σ = {sigma}: {ARCH[archs[1]].label} − {ARCH[archs[0]].label} = "
                                 f"{diff:+.0f} per body, p = {p:.2g} ({n} seed(s) paired)")
                if (label, e, sigma) in marks:   # the speeds of the seeds the test pairs, as its diff
                    paired = set(res[0]) & set(res[1])
                    speeds = [median_speed(results(e, a, sigma, sigma, "speeds"), paired) for a in archs]
                    verdicts.append(verdict(archs, marks[label, e, sigma], diff, p, n)
                                    | {"env": e, "sigma": sigma, "speeds": speeds})
            rows.append(row)
        table = {"label": label, "caption": caption + caption_tail, "header": header, "rows": rows, "tests": tests}
        return table | ({"verdicts": verdicts, "near_paper": near_paper(rows)} if compare_paper else {})
    train_sigma, caption = GRID_TABLES[label]
    header = ["Env σ"] + [ARCH[a].label for a in PAPER_ARCH_ORDER]
    rows = []
    for e in envs:
        for sigma in (sigmas if train_sigma is None else SIGMAS_TEST):
            trained = sigma if train_sigma is None else train_sigma
            rows.append([(f"{ENV[e].label} σ={sigma}", False)] + [
                (cell(e, a, trained, sigma), False) for a in PAPER_ARCH_ORDER])
    table = {"label": label, "caption": caption + caption_tail, "header": header, "rows": rows}
    return table | ({"near_paper": near_paper(rows)} if compare_paper else {})


# --- Ours against the paper's verdicts --------------------------------------------------------
def _mark(archs, winner):
    """"TCN > DMAP", or "no difference" when winner is None."""
    if winner is None:
        return "no difference"
    return f"{ARCH[winner].label} > {ARCH[next(a for a in archs if a != winner)].label}"


def verdict_text(v):
    """"Hopper σ = 0.3: paper TCN > DMAP; ours TCN > DMAP (p = 2.3e-09, 3 seeds): agree"."""
    mark = functools.partial(_mark, v["archs"])
    ours = f"ours {mark(v['ours'])} (p = {v['p']:.2g}, {v['n']} seed(s))" if v["n"] else "ours untested (no cells)"
    return f"{ENV[v['env']].label} σ = {v['sigma']}: paper {mark(v['paper'])}; {ours}: {v['agreement']}"


VERDICT_COLUMNS = ("body", "σ", "table", f"paper (p < {P_BOLD:g})", "ours", "difference", "per body", "p", "seeds",
                   "m/s", "verdict", "direction")


def verdict_rows(tables):
    """Every verdict of the two-arch tables, one row of VERDICT_COLUMNS each, by body then σ:
    the scorecard a reviewer reads first. An untested row keeps its place, its numbers None."""
    rows = []
    for t in tables:
        for v in t.get("verdicts", []):
            first, second = (ARCH[a].label for a in v["archs"])
            tested = v["n"] > 0
            rows.append((ENV_NAMES.index(v["env"]), v["sigma"], [
                ENV[v["env"]].label, v["sigma"], t["label"], _mark(v["archs"], v["paper"]),
                _mark(v["archs"], v["ours"]) if tested else "untested", f"{second} − {first}",
                v["diff"] if tested else None, v["p"] if tested else None, v["n"],
                v["speeds"][::-1] if tested else None, v["agreement"], v["direction"] or ""]))   # speeds: A, B of "A − B"
    return [row for *_, row in sorted(rows, key=lambda r: r[:2])]   # a stable sort keeps the tables' order


def verdict_summary(tables):
    """"paper verdicts: k of n tested agree; m untested" over every table's verdicts."""
    vs = [v for t in tables for v in t.get("verdicts", [])]
    tested = [v for v in vs if v["agreement"] != "untested"]
    agree = sum(v["agreement"] == "agree" for v in tested)
    return f"paper verdicts: {agree} of {len(tested)} tested agree; {len(vs) - len(tested)} untested"


def render_verdicts(tables, fmt):
    """The scorecard (verdict_rows) as CSV, or as Markdown with verdict_summary under it."""
    rows = verdict_rows(tables)
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow([name for c in VERDICT_COLUMNS for name in (("m/s A", "m/s B") if c == "m/s" else (c,))])
        for *head, diff, p, n, speeds, agreement, direction in rows:   # numbers as numbers; untested: empty
            numbers = ["", ""] if diff is None else [f"{diff:.2f}", f"{p:.3g}"]
            speeds = ["" if s is None else f"{s:.3f}" for s in speeds or (None, None)]
            writer.writerow([*head, *numbers, n, *speeds, agreement, direction])
        return buf.getvalue()
    lines = ["**The paper's verdicts against ours**: each mark of the paper's two-arch tables (bold: a "
             f"paired t-test at p < {P_BOLD:g}; unmarked: no difference) beside our paired t-test of the "
             "same two archs over the test bodies, on per-body means over the seeds both have; m/s: "
             f"each cell's median test-body speed, in the difference's order ({STANDING_MARK}: it stands); "
             "direction: where the paper has a winner, whether our difference favours it (same) or the other "
             "arch (opposite), at any p.", ""]

    def md(head, diff, p, n, speeds, agreement, direction):   # A, B of the difference "A − B"
        numbers = ["", ""] if diff is None else [f"{diff:+.0f}", f"{p:.2g}"]
        return [*head, *numbers, n, "" if speeds is None else " / ".join(map(speed_text, speeds)), agreement, direction]
    lines += md_lines(VERDICT_COLUMNS, [md(row[:6], *row[6:]) for row in rows])
    return "\n".join(lines + ["", verdict_summary(tables)]) + "\n"


def comparison_lines(table):
    """The lines under a table that compare it with the paper (--compare-paper): the verdicts of a
    two-arch table, then how many cells lie near the paper's means."""
    lines = []
    if table.get("verdicts"):
        lines += ["", f"The paper's verdicts (its bold marks, p < {P_BOLD:g}) against ours:"]
        lines += [f"- {verdict_text(v)}" for v in table["verdicts"]]
    if "near_paper" in table:
        k, n = table["near_paper"]
        lines += ["", f"Within ±{NEAR_PAPER:.0%} of the paper's mean: {k} of {n} cells with results."]
    return lines


CSV_QUANTITIES = ("mean", "SEM", "median speed (m/s)", "seeds", "paper mean", "paper SEM",
                  "ours - paper per body", "p vs paper")


def _csv_values(c):
    """A cell's CSV_QUANTITIES; empty where missing."""
    values = (c["mean"], c["sem"], c["speed"], c["seeds"], *(c["paper"] or (None, None)),
              *(c.get("vs_paper") or (None, None)))
    return ["" if v is None or not math.isfinite(v) else f"{v:.{digits}}" if digits == "3g" else f"{v:.{digits}f}"
            for v, digits in zip(values, (1, 1, 3, 0, 0, 0, 1, "3g"))]


TEX_TEXT = {"±": r"$\pm$", "σ": r"$\sigma$", STANDING_MARK: r"$^{\dagger}$", "<": "$<$", ">": "$>$", MISSING: "---",
            "−": "$-$", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#"}


def tex_text(text):
    """Plain text (captions, headers, row labels) for LaTeX: its symbols in math mode, `x` as
    \\texttt{x}, TeX's special characters escaped."""
    text = "".join(TEX_TEXT.get(ch, ch) for ch in text)
    return re.sub(r"`([^`]*)`", r"\\texttt{\1}", text)


def render_table(table, fmt):
    header, rows = table["header"], table["rows"]
    if fmt == "md":
        def md(c, bold):
            text = c if isinstance(c, str) else cell_text(c)
            return f"**{text}**" if bold else text
        lines = [f"**{table['label']}**: {table['caption']}", ""]
        lines += md_lines(header, [[md(*c) for c in row] for row in rows])
        if table.get("tests"):
            lines += ["", PAIRED_TEST_LINE] + [f"- {t}" for t in table["tests"]]
        return "\n".join(lines + comparison_lines(table)) + "\n"
    if fmt == "tex":
        def tex(c, bold):
            text = tex_text(c) if isinstance(c, str) else cell_text(c, "tex")
            return f"{{\\boldmath\\bfseries {text}}}" if bold else text
        lines = [r"\begin{table}[ht!]", f"  \\caption{{{tex_text(table['caption'])}}}",
                 f"  \\label{{{table['label']}}}", r"  \centering",
                 f"  \\begin{{tabular}}{{l{'r' * (len(header) - 1)}}}", r"  \toprule",
                 "  " + " & ".join(map(tex_text, header)) + r" \\", r"  \midrule"]
        lines += ["  " + " & ".join(tex(*c) for c in row) + r" \\" for row in rows]
        lines += [r"  \bottomrule", r"  \end{tabular}"]
        lines += [f"  % {t}" for t in ([PAIRED_TEST_LINE] + table["tests"] if table.get("tests") else [])]
        lines += [f"  % {t}" for t in comparison_lines(table) if t]
        lines += [r"\end{table}"]
        return "\n".join(lines) + "\n"
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf)   # one number per column: mean, SEM, median speed, seeds, the paper's
        writer.writerow(header[:1] + [f"{h} {q}" for h in header[1:] for q in CSV_QUANTITIES] + ["bold"])
        for (label, _), *cells in rows:
            writer.writerow([label] + [v for c, _ in cells for v in _csv_values(c)]
                            + [";".join(h for h, (_, bold) in zip(header[1:], cells) if bold)])
        for t in table.get("tests", []):          # one line per comparison, below the table
            writer.writerow([PAIRED_TEST_LINE, t])
        for v in table.get("verdicts", []):       # the paper's verdict and ours, one row each
            writer.writerow(["paper verdict", v["env"], v["sigma"], v["paper"] or "none", v["ours"] or "none",
                             "" if not v["n"] else f"{v['p']:.3g}", v["n"], v["agreement"]])
        if "near_paper" in table:
            writer.writerow([f"within {NEAR_PAPER:.0%} of the paper's mean", *table["near_paper"]])
        return buf.getvalue()
    raise DmapError(f"unknown format {fmt!r}: choose from {', '.join(FORMATS)}")


# --- The grid, then its tables ----------------------------------------------------------------
@dataclasses.dataclass
class GridReport:
    """What reproduce_grid found and did: each cell's state before, the cells it filled and those
    that failed, the tables built afterwards (label -> build_table's dict), the cells left
    missing (not asked to train) with the CPU-hours they would take, and the broken cells (cell ->
    what is wrong; never retrained without --force)."""
    before: dict
    todo: list
    failed: dict
    tables: dict
    missing: list
    missing_cpu_h: float
    broken: dict


def reproduce_grid(root, envs, archs, sigmas, seeds, profile, n_bodies=TESTSET_SIZE, train_missing=False, jobs=1,
                   executor="local", address=None, cpus_per_cell=1, tables=TABLES, compare_paper=False, log=print,
                   testset="ours"):
    """Every (env, arch, sigma, seed) cell: evaluate what is trained, train what is missing when
    train_missing, then build the tables from what is cached. Logs one line on the grid first."""
    check_positive("jobs", jobs)
    check_positive("cpus-per-cell", cpus_per_cell)
    cells = [Cell(e, a, s, k) for e in envs for a in archs for s in sigmas for k in seeds]
    artifacts = Artifacts(root)
    before = {c: artifacts.state(c, profile, n_bodies, testset) for c in cells}
    counts = {s: sum(v == s for v in before.values()) for s in ("evaluated", "trained", "missing", "broken")}
    broken = {c: artifacts.problem(c) for c in cells if before[c] == "broken"}
    missing = [c for c in cells if before[c] == "missing"]
    measured = measured_train_s(artifacts, profile)
    priced = {(c.source.env, c.source.arch) for c in missing} & set(measured)

    def trained(c):
        return artifacts.trained(c, profile) is not None
    # cached: each stopped run is priced here and again in its log line below
    left = functools.cache(functools.partial(left_to_train_s, artifacts, profile=profile, measured=measured))
    cpu_h = estimate_cpu_s(missing, profile, n_bodies, trained, measured, left) / 3600
    log(f"grid: {len(envs)} env x {len(archs)} arch x {len(sigmas)} sigma x {len(seeds)} seed = "
        f"{len(cells)} cells, profile {profile}; evaluated {counts['evaluated']}, trained but not "
        f"evaluated {counts['trained']}, missing {counts['missing']} (about {cpu_h:.1f} CPU-hours to fill"
        + (f"; {len(priced)} (env, arch) priced from the wall times of trained cells or, where none is, "
           "a stopped run's pace" if priced else "") + ")"
        + (f", broken {counts['broken']} (listed at the end)" if broken else ""))
    for c in dict.fromkeys(t for m in missing for t in m.trains):   # stopped runs: priced for what is left
        done, refused = (0.0, None) if trained(c) else stopped_run(artifacts, c, profile)
        if done > 0:
            how = ("is training now (another process: --train waits for it)" if artifacts.training_now(c) else
                   "resumes from its checkpoint" if Artifacts.files(artifacts.dir(c)).checkpoint.exists() else
                   Artifacts.GOES_ON_WARM)
            log(f"  {c.label} {how}; its curve: {training_progress(artifacts.dir(c), TrainConfig.for_cell(c, profile))}; "
                f"about {left(c) / 3600:.1f} h of a core left")
        elif refused:
            log(f"  {c.label} is priced from scratch: {refused}")
    todo = [c for c in cells if before[c] == "trained" or (train_missing and before[c] == "missing")]
    if todo and not train_missing and not os.access(root, os.W_OK):   # a read-only copy: tables only
        log(f"{root} is read-only: {len(todo)} trained cells are not evaluated (shown as {MISSING})")
        todo = []
    if todo and executor == "ray":
        start_ray(address)
        artifacts = Artifacts(Path(root).resolve())   # the path every node sees
    failed = run_grid(artifacts, todo, profile, n_bodies, jobs, train_missing, log=log, executor=executor,
                      cpus_per_cell=cpus_per_cell, testset=testset) if todo else {}
    built = {label: build_table(label, artifacts, envs, sigmas, seeds, profile, n_bodies, compare_paper, testset)
             for label in tables}
    return GridReport(before, todo, failed, built, [c for c in missing if not train_missing], cpu_h, broken)


# =============================================================================================
# 13. Figures
# Owns the paper's figures (PNG + PDF) from cached cells; the analyses that need new episodes
# run the trained policies. Uses sections 1-12.
# =============================================================================================

# Each figure reads cached cells only (training happens in `train` / `reproduce --train`); the
# analyses that need new episodes (attention, UMAP, sweep, adaptation) run the trained policies.
NEEDS_ANT = ("limb_sweep",)   # the paper's single-limb sweep is of the Ant, whatever --envs says
WINDOW = 30  # steps per speed average (paper §4.4)
# Bodies per seed the analyses run: each is a 1000-step episode, and attention + UMAP + adaptation
# on 100 bodies x 3 seeds are 1.7 M env steps (~25 min on one core); 20 keep `figures` near 5 min
ANALYSIS_BODIES = 20


class MissingCells(DmapError):
    """A figure's cells are not trained or evaluated yet (the message lists them)."""


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plt.rcParams.update({"font.size": 8, "axes.titlesize": 9, "axes.spines.top": False,
                         "axes.spines.right": False, "legend.frameon": False, "figure.dpi": 150,
                         "figure.constrained_layout.use": True})
    return plt


def save_figure(fig, out_dir, name):
    """PNG (200 dpi) and PDF, each written atomically; no creation date, so a rebuild from the
    same cells gives the same bytes (and leaves git clean). A figure whose numbers come from the
    episodes it ran (fig.numbers: a header and rows) also writes them as <name>.csv."""
    for ext in ("png", "pdf"):
        buffer = io.BytesIO()
        metadata = {"CreationDate": None} if ext == "pdf" else {"Software": None}
        fig.savefig(buffer, format=ext, bbox_inches="tight", dpi=200, metadata=metadata)
        write_atomic(Path(out_dir) / f"{name}.{ext}", buffer.getvalue())
    if numbers := getattr(fig, "numbers", None):
        buffer = io.StringIO()
        csv.writer(buffer, lineterminator="\n").writerows(numbers)
        write_atomic(Path(out_dir) / f"{name}.csv", buffer.getvalue().encode())
    _plt().close(fig)


def legend(ax, **kw):
    """A legend only where something is labelled (matplotlib warns on an empty one)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def say_if_empty(ax, why="not trained or not evaluated yet"):
    """A panel with nothing drawn says why, rather than show empty axes."""
    if not ax.has_data():
        ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, color="0.4")


def _trained(ctx, env_name, arch, sigma):
    """{seed: cell dir} of the asked seeds trained with ctx's profile; the others are missing."""
    found, missing = {}, []
    for seed in ctx["seeds"]:
        cell = Cell(env_name, arch, sigma, seed)
        d = ctx["artifacts"].trained(cell, ctx["profile"])
        if d is not None:
            found[seed] = d
        else:
            missing.append(cell.label)
    return found, missing


def _require(missing, what, ctx=None, fig=None):
    """Raise MissingCells naming what is missing. With --partial (ctx["partial"]) a figure that drew
    something is kept with its gaps: a footnote names every missing cell, and ctx["gaps"] too."""
    missing = list(dict.fromkeys(missing))   # an RMA cell's Oracle may be asked for twice
    if not missing:
        return
    if fig is not None and ctx.get("partial") and any(ax.has_data() for ax in fig.axes):
        cells = list(dict.fromkeys(m.split(" (")[0] for m in missing))   # a cell once, whatever it lacks
        ctx.setdefault("gaps", {})[what] = cells
        note = f"Not drawn, not trained or not evaluated yet ({len(cells)}): " + ", ".join(cells)
        fig.text(0.0, 0.0, "\n".join(textwrap.wrap(note, 150)), fontsize=6, color="0.35", va="top")
        return
    shown = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6 else "")
    raise MissingCells(f"{what}: missing {shown} (python dmap.py reproduce --train ... fills them)")


def _per_body(ctx, env_name, arch, sigma, test_sigma, missing):
    """Per-body mean return over the asked seeds (None if any seed is missing)."""
    res = ctx["artifacts"].results(Point(env_name, arch, sigma), ctx["seeds"], test_sigma, ctx["n_bodies"],
                                   ctx["profile"], "returns")
    lost = [Cell(env_name, arch, sigma, k).label + f" (eval σ {test_sigma})" for k in ctx["seeds"] if k not in res]
    missing += lost
    return None if lost else np.mean(list(res.values()), axis=0)


def fig_curves(ctx):
    """Training return and forward speed (means of the last 10 episodes) vs env steps, mean ± SEM
    over seeds: a return near 1000 with a speed near 0 is a policy that learned to stand."""
    plt, pairs = _plt(), [(e, s) for e in ctx["envs"] for s in ctx["sigmas"]]
    panels = ((("simple", "oracle"), "train_return"), (("oracle", "tcn", "dmap"), "train_return"),
              (("simple", "oracle", "tcn", "dmap"), "train_speed"))
    fig, axes = plt.subplots(len(pairs), 3, figsize=(10.5, 2.2 * len(pairs)), squeeze=False)
    missing = []
    for row, (e, sigma) in enumerate(pairs):
        for col, (archs, column) in enumerate(panels):
            ax, older = axes[row, col], False
            for arch in archs:
                cells, lost = _trained(ctx, e, arch, sigma)
                missing += lost if col < 2 else []
                if lost:
                    continue
                curves = [read_curve(Artifacts.files(d).curve) for d in cells.values()]
                if any(column not in c.dtype.names for c in curves):   # trained before speeds were kept
                    older = True
                    continue
                n = min(len(c) for c in curves)
                y = np.array([c[column][:n] for c in curves])
                with warnings.catch_warnings():   # a row before any seed's first episode ended: a gap
                    warnings.simplefilter("ignore", RuntimeWarning)
                    x, mean = curves[0]["env_step"][:n], np.nanmean(y, 0)
                    sem = np.nanstd(y, 0, ddof=1) / np.sqrt(len(y)) if len(y) > 1 else np.zeros_like(mean)
                ax.plot(x, mean, color=ARCH[arch].color, label=ARCH[arch].label, lw=1.2)
                ax.fill_between(x, mean - sem, mean + sem, color=ARCH[arch].color, alpha=0.25, lw=0)
            ax.set(title=f"{ENV[e].label}, σ = {sigma}", xlabel="env steps",
                   ylabel="training return" if column == "train_return" else "forward speed (m/s)")
            say_if_empty(ax, f"no {column} in these curve.csv files\n(trained before it was recorded)" if older
                         else "not trained yet")
            if column == "train_speed":   # headroom: a legend anywhere else hides the late speeds
                low, high = ax.get_ylim()
                ax.set_ylim(low, high + 0.3 * (high - low))
                legend(ax, loc="upper right", ncol=2)
            else:
                legend(ax, loc="best")
    _require(missing, "learning curves", ctx, fig)
    fig.suptitle(f"Learning curves, mean ± SEM over {len(ctx['seeds'])} seed(s), profile {ctx['profile']}")
    return fig


def sigmoid(x, top, scale, centre, bottom):
    """A decreasing logistic curve: top + bottom at x << centre, bottom at x >> centre."""
    return bottom + top / (1.0 + np.exp((x - centre) / scale))


def fit_sigmoid(x, y):
    """Least-squares sigmoid parameters (scipy.optimize.curve_fit), or None when it fails."""
    from scipy.optimize import curve_fit
    x, y = np.asarray(x, float), np.asarray(y, float)
    p0 = [np.ptp(y) or 1.0, (np.ptp(x) or 1.0) / 5, np.median(x), y.min()]
    try:
        return curve_fit(sigmoid, x, y, p0=p0, maxfev=20_000)[0]
    except (RuntimeError, ValueError):
        return None


def _env_sigma_panels(ctx, rows=1):
    """Rows of panels, a column per (env, training sigma): (figure, [(axes column, (env, sigma))])."""
    pairs = [(e, s) for e in ctx["envs"] for s in ctx["sigmas"]]
    fig, axes = _plt().subplots(rows, len(pairs), figsize=(3.2 * len(pairs), 2.6 * rows), squeeze=False)
    return fig, [(axes[:, i] if rows > 1 else axes[0, i], pair) for i, pair in enumerate(pairs)]


# An episode shorter than this is a fall, not a gait: a short-legged Hopper that topples forward
# covers its distance in a few steps, 3-12 m/s "speeds" that would squash every gait on the axis.
FELL_STEPS = 100


def _gait_speeds(ctx, env_name, arch, sigma, test_sigma):
    """Per-body forward speed, mean over the seeds whose episode lasted FELL_STEPS or more (NaN
    where the body fell sooner in every seed); None if a seed lacks speeds."""
    found = [ctx["artifacts"].results(Point(env_name, arch, sigma), ctx["seeds"], test_sigma, ctx["n_bodies"],
                                      ctx["profile"], field) for field in ("speeds", "lengths")]
    if any(len(f) < len(ctx["seeds"]) for f in found):
        return None
    (speeds, lengths) = (np.array([f[k] for k in ctx["seeds"]], float) for f in found)
    walked = lengths >= FELL_STEPS
    count = walked.sum(0)
    return np.where(count > 0, np.where(walked, speeds, 0).sum(0) / np.maximum(count, 1), np.nan)


def fig_intensity(ctx):
    """Return (top) and forward speed (bottom) vs ||p|| of every IID and OOD test body (a point
    per body, mean over seeds; returns with a sigmoid fit). The speeds leave out the episodes
    shorter than FELL_STEPS (falls); eval files without speeds leave the bottom row empty."""
    fig, panels = _env_sigma_panels(ctx, rows=2)
    missing = []
    for (ax, ax_speed), (e, sigma) in panels:
        for arch in ("oracle", "tcn", "dmap"):
            for axis, field in ((ax, "returns"), (ax_speed, "speeds")):
                xs, ys = [], []
                for test_sigma in SIGMAS_TEST:
                    r = (_per_body(ctx, e, arch, sigma, test_sigma, missing) if field == "returns"
                         else _gait_speeds(ctx, e, arch, sigma, test_sigma))
                    if r is not None:
                        xs.append(np.linalg.norm(load_testset(e, test_sigma)[0][:len(r)], axis=1))
                        ys.append(r)
                if len(xs) < len(SIGMAS_TEST):
                    continue
                x, y = np.concatenate(xs), np.concatenate(ys)
                fell = np.isnan(y)
                label = ARCH[arch].label + (f" ({fell.sum()} fell)" if fell.any() else "")
                axis.scatter(x[~fell], y[~fell], s=4, alpha=0.4, color=ARCH[arch].color, lw=0,
                             label=label if field == "speeds" else None)
                params = fit_sigmoid(x, y) if field == "returns" else None
                if params is not None:
                    grid = np.linspace(x.min(), x.max(), 200)
                    axis.plot(grid, sigmoid(grid, *params), color=ARCH[arch].color, label=ARCH[arch].label)
        ax.set(title=f"{ENV[e].label}, trained σ = {sigma}", ylabel="return")
        ax_speed.set(xlabel="perturbation ||p||", ylabel=f"forward speed (m/s)\nepisodes ≥ {FELL_STEPS} steps")
        say_if_empty(ax)
        say_if_empty(ax_speed)
        ax_speed.axhline(STANDING_SPEED, color="k", lw=0.6, ls=":")
        legend(ax)
        legend(ax_speed)
    _require(missing, "reward vs perturbation intensity", ctx, fig)
    return fig


NORMALISED_CLIP = (0.0, 3.0)   # a body where Oracle scores ~0 would otherwise give a ratio of +-100


def split_tests(sigma):
    """The test σs that are IID for training σ (test σ <= train σ, the paper's §4) and the OOD ones."""
    return {"IID": [t for t in SIGMAS_TEST if t <= sigma], "OOD": [t for t in SIGMAS_TEST if t > sigma]}


def oracle_ratios(returns, oracle):
    """Per-body return / Oracle's return, where Oracle's is > 0 (two negative returns would give a
    positive ratio); -> (the ratios, how many bodies were left out)."""
    ratio = np.asarray(returns, float) / np.where(np.asarray(oracle) > 0, oracle, np.nan)
    return ratio[np.isfinite(ratio)], int((~np.isfinite(ratio)).sum())


def fig_normalised(ctx):
    """Per-body return / Oracle's return, DMAP and TCN, IID (test σ <= train σ, the paper's
    definition) and OOD (test σ > train σ). A body where Oracle's return is <= 0 has no meaningful
    ratio (two negative returns give a positive one): it is left out. Ratios are clipped to
    NORMALISED_CLIP; the panel says how many bodies were left out and how many clipped."""
    fig, panels = _env_sigma_panels(ctx)
    missing = []
    for ax, (e, sigma) in panels:
        data, labels, colors, clipped, dropped, n = [], [], [], 0, 0, 0
        for split, tests in split_tests(sigma).items():
            for arch in ("dmap", "tcn"):
                ratios = []
                for t in tests:
                    r, oracle = _per_body(ctx, e, arch, sigma, t, missing), _per_body(ctx, e, "oracle", sigma, t, missing)
                    if r is not None and oracle is not None:
                        ratios.append(oracle_ratios(r, oracle))
                if ratios and len(ratios) == len(tests):
                    ratio = np.concatenate([r for r, _ in ratios])
                    dropped += sum(d for _, d in ratios)
                    clipped, n = clipped + int(((ratio < NORMALISED_CLIP[0]) | (ratio > NORMALISED_CLIP[1])).sum()), n + len(ratio)
                    data.append(np.clip(ratio, *NORMALISED_CLIP))
                    labels.append(f"{ARCH[arch].label}\n{split} (σ {', '.join(map(str, tests))})")
                    colors.append(ARCH[arch].color)
        if data:
            parts = ax.violinplot(data, showmedians=True)
            for body, color in zip(parts["bodies"], colors):
                body.set_color(color)
            ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=6)
        say_if_empty(ax)
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        counts = (f"\n{clipped} of {n} ratios clipped to [{NORMALISED_CLIP[0]:g}, {NORMALISED_CLIP[1]:g}]"
                  f"\n{dropped} bodies with Oracle <= 0 left out") if data else ""
        ax.set(title=f"{ENV[e].label}, trained σ = {sigma}{counts}", ylabel="return / Oracle return")
    _require(missing, "Oracle-normalised rewards", ctx, fig)
    return fig


def _actors(ctx, env_name, arch, sigma, missing):
    cells, lost = _trained(ctx, env_name, arch, sigma)
    missing += lost
    return [load_policy(d)[0] for d in cells.values()] if not lost else []


def _counted(ctx, what, actors, episodes_each):
    """The actors, with a progress line (episodes done / total) after each one's batch of episodes."""
    for i, actor in enumerate(actors, 1):
        yield actor
        ctx.get("log", lambda *_: None)(f"    {what}: {i * episodes_each}/{len(actors) * episodes_each} episodes")


def fig_attention(ctx):
    """Mean attention K over time and IID test bodies (and seeds), one heatmap per env."""
    plt, sigma = _plt(), ctx["sigmas"][0]
    missing = []
    actors = {e: _actors(ctx, e, "dmap", sigma, missing) for e in ctx["envs"]}
    _require(missing, "attention heatmaps")   # before any episode runs
    fig, axes = plt.subplots(1, len(ctx["envs"]), figsize=(3.6 * len(ctx["envs"]), 5), squeeze=False)
    fig.numbers = [("env", "channel", "joint", "mean_K")]
    for ax, e in zip(axes[0], ctx["envs"]):
        bodies = load_testset(e, sigma)[0][:ctx["analysis_bodies"]]
        K = np.mean([tr["K"].mean(0) for a in _counted(ctx, f"attention {e}", actors[e], len(bodies))
                     for tr in trace_bodies(a, e, bodies, ctx["episode_steps"])], axis=0)
        channels = ENV[e].state_names + tuple(f"a: {n}" for n in ENV[e].action_names)
        fig.numbers += [(e, c, j, float(K[i, k])) for i, c in enumerate(channels) for k, j in enumerate(ENV[e].action_names)]
        im = ax.imshow(K, aspect="auto", cmap="viridis")
        ax.set_yticks(range(K.shape[0]), channels, fontsize=6)
        ax.set_xticks(range(K.shape[1]), ENV[e].action_names, rotation=60, ha="right", fontsize=6)
        ax.set_title(f"{ENV[e].label}, σ = {sigma}: mean K\n({len(actors[e])} seeds × {len(bodies)} IID test bodies)",
                     fontsize=8)
        fig.colorbar(im, ax=ax, fraction=0.05)
    return fig


def _squared_distances(a):
    """||a_t - a_t'||^2 for every pair of rows, from the Gram matrix: T x T memory, not T x T x D."""
    sq = np.einsum("ij,ij->i", a, a)
    return np.maximum(sq[:, None] + sq[None] - 2.0 * a @ a.T, 0.0)


def tangling(x, eps=None):
    """Russo et al. (2018): Q(t) = max_t' ||dx_t - dx_t'||^2 / (||x_t - x_t'||^2 + eps), per t.

    dx is the one-step difference; eps defaults to 0.1 x the mean squared norm of centred x."""
    x = np.asarray(x, float).reshape(len(x), -1)
    dx, x = np.diff(x, axis=0), x[:-1]
    if eps is None:
        eps = 0.1 * np.mean(np.sum((x - x.mean(0)) ** 2, axis=1))
    return (_squared_distances(dx) / (_squared_distances(x) + eps)).max(axis=1)


def _embed(data, k=3):
    """k-D embedding: UMAP when umap-learn is installed, else PCA (said in the title)."""
    try:   # `pip uninstall umap-learn` leaves numba's cache, a umap/ folder that imports empty
        from umap import UMAP
    except ImportError:
        centred = data - data.mean(0)
        return centred @ np.linalg.svd(centred, full_matrices=False)[2][:k].T, "PCA"
    # umap-learn 0.6 warns that a later release changes its default layout: keep the 0.5.x one
    # (our figures') where the option exists; with random_state it runs one thread anyway
    legacy = {"compatibility_layout": True} if "compatibility_layout" in inspect.signature(UMAP).parameters else {}
    return UMAP(n_components=k, random_state=0, n_jobs=1, **legacy).fit_transform(data), "UMAP"


def _windows_of(series, length=T):
    """(steps, D) -> (steps - length + 1, D * length): the flattened last `length` rows at each step."""
    return np.lib.stride_tricks.sliding_window_view(series, length, axis=0).reshape(len(series) - length + 1, -1)


def embedded_trajectories(traces, n_s):
    """The paper's analysis (§4, appendix on embeddings): the observations O(t) (N_S x T), the
    actions A(t) (N_A x T) and the attention K(t) of each episode, each space embedded in 3-D over
    all episodes together; -> ({space: [per-episode (steps, 3) trajectory]}, method). The steps are
    those with a full window, t >= T - 1; each episode has more than one (the caller's choice)."""
    series = {"observations O(t)": [_windows_of(tr["x"][:, :n_s]) for tr in traces],
              "actions A(t)": [_windows_of(tr["x"][:, n_s:]) for tr in traces],
              "attention K(t)": [tr["K"].reshape(len(tr["K"]), -1)[T - 1:] for tr in traces]}
    if not traces:
        return {space: [] for space in series}, "PCA"
    out = {}
    for space, parts in series.items():
        points, method = _embed(np.concatenate(parts))
        out[space] = np.split(points, np.cumsum([len(p) for p in parts])[:-1])
    return out, method


def fig_umap(ctx):
    """As the paper: O(t), A(t) and K(t) embedded in 3-D (first two axes drawn) for 3 bodies, with
    the tangling Q of each trajectory; and Q(attention) vs Q(observations), Q(actions) per IID
    test body."""
    plt, e, sigma = _plt(), ctx["envs"][0], ctx["sigmas"][0]
    missing = []
    actors = _actors(ctx, e, "dmap", sigma, missing)
    _require(missing, "UMAP / tangling")
    bodies = load_testset(e, sigma)[0][:max(3, ctx["analysis_bodies"])]
    traces = trace_bodies(actors[0], e, bodies, ctx["episode_steps"])
    kept = [i for i, tr in enumerate(traces) if len(tr["x"]) > T + 1]   # more than one full window
    ctx.get("log", lambda *_: None)(f"    umap: {len(kept)}/{len(traces)} episodes long enough to embed")
    trajectories, method = embedded_trajectories([traces[i] for i in kept], len(ENV[e].state_names))
    q = {space: np.array([tangling(p).mean() for p in parts]) for space, parts in trajectories.items()}
    fig, axes = plt.subplots(1, 4, figsize=(13, 3))
    fig.numbers = [("test_body", "embedding", *(space.split()[0] + "_mean_Q" for space in q))]
    fig.numbers += [(i, method, *map(float, row)) for i, row in zip(kept, zip(*q.values()))]
    for ax, (space, parts) in zip(axes, trajectories.items()):
        for i, points in enumerate(parts[:3]):
            ax.plot(*points[:, :2].T, lw=0.8, label=f"body {i}: mean Q = {q[space][i]:.3g}")
        ax.set(title=f"{space}, {method}", xticks=[], yticks=[])
        legend(ax, fontsize=6)
    attention = q["attention K(t)"]
    for space, color in (("observations O(t)", ARCH["dmap"].color), ("actions A(t)", ARCH["tcn"].color)):
        axes[3].scatter(q[space], attention, s=8, color=color, label=space.split()[0])
    if len(attention):
        top = max(float(np.max(list(q.values()))), 1e-9)
        axes[3].plot([0, top], [0, top], color="k", lw=0.6, ls="--")
    axes[3].set(xlabel="mean Q of the inputs", ylabel="mean Q of the attention",
                title=f"tangling, per test body ({len(attention)} with > {T + 1} steps)")
    legend(axes[3], fontsize=6)
    note = "" if method == "UMAP" else " (umap-learn is not installed: PCA instead; pip install umap-learn)"
    fig.suptitle(f"{ENV[e].label}, σ = {sigma}, DMAP seed {ctx['seeds'][0]}{note}")
    return fig


def fig_limb_sweep(ctx):
    """Ant: one leg shortened from 0 % to 100 % (p = -1 leaves a stub), DMAP return ± SEM over seeds,
    one panel per training σ (the paper: a larger σ gives a more robust DMAP)."""
    plt, sigmas = _plt(), ctx["sigmas"]
    missing = []
    actors = {sigma: _actors(ctx, "ant", "dmap", sigma, missing) for sigma in sigmas}
    _require(missing, "ant limb sweep")
    names = ENV["ant"].names
    legs = [n for n in names if n.endswith("_leg_length")]
    fractions = np.linspace(0, 1, ctx["sweep_points"])
    bodies = np.zeros((len(legs) * len(fractions), len(names)))
    for i, leg in enumerate(legs):
        bodies[i * len(fractions):(i + 1) * len(fractions), names.index(leg)] = -fractions
    fig, axes = plt.subplots(1, len(sigmas), figsize=(4 * len(sigmas), 2.8), sharey=True, squeeze=False)
    fig.numbers = [("train_sigma", "leg", "shortened_pct", "mean_return", "sem", "seeds")]
    for ax, sigma in zip(axes[0], sigmas):
        returns = np.array([np.concatenate([evaluate_bodies(a, "ant", bodies[chunk], [EVAL_SEED] * len(
            bodies[chunk]), max_episode_steps=ctx["episode_steps"])["returns"] for chunk in body_chunks(len(bodies))])
            for a in _counted(ctx, f"limb sweep σ {sigma}", actors[sigma], len(bodies))])
        returns = returns.reshape(len(actors[sigma]), len(legs), len(fractions))
        for i, leg in enumerate(legs):
            mean, label = returns[:, i].mean(0), leg.replace("_length", "")
            sem = returns[:, i].std(0, ddof=1) / np.sqrt(len(returns)) if len(returns) > 1 else np.zeros_like(mean)
            ax.errorbar(100 * fractions, mean, yerr=sem, marker="o", ms=3, capsize=2, label=label)
            fig.numbers += [(sigma, label, round(100 * f, 6), m, e, len(returns)) for f, m, e in zip(fractions, mean, sem)]
        ax.set(xlabel="leg shortened by (%)", title=f"DMAP trained at σ = {sigma}")
    axes[0][0].set_ylabel("Ant return")
    legend(axes[0][0])
    return fig


def _windows(speed, n):
    """Speed averaged over consecutive WINDOW-step windows, NaN-padded to n windows."""
    w = np.full(n, np.nan)
    k = min(n, len(speed) // WINDOW)
    w[:k] = speed[:k * WINDOW].reshape(k, WINDOW).mean(1)
    return w


def fig_adaptation(ctx):
    """Centre-of-mass speed per 30-step window, RMA vs DMAP: from rest with an unseen (test) body,
    and after set_morphology to another test body in mid-episode (beyond the paper)."""
    plt, e, sigma = _plt(), ctx["envs"][0], ctx["sigmas"][0]
    missing = []
    actors = {arch: _actors(ctx, e, arch, sigma, missing) for arch in ("rma", "dmap")}
    _require(missing, "adaptation speed")
    steps, n = ctx["episode_steps"], ctx["episode_steps"] // WINDOW
    bodies = load_testset(e, sigma)[0][:max(2, ctx["analysis_bodies"])]
    fig, axes = plt.subplots(1, 2, figsize=(7.5, 2.8), sharey=True)
    fig.numbers = [("arch", "switched", "window_mid_step", "mean_speed", "sem", "episodes_running")]
    for arch, arch_actors in actors.items():
        for ax, switch in ((axes[0], False), (axes[1], True)):
            label = f"adaptation {arch}{', switched' if switch else ''}"
            w = np.array([_windows(tr["speed"], n) for a in _counted(ctx, label, arch_actors, len(bodies))
                          for tr in trace_bodies(a, e, bodies, steps, np.roll(bodies, -1, 0) if switch else None)])
            mean = np.nanmean(w, 0)
            # over the episodes still running in each window (a fallen body's windows are NaN)
            sem = np.nanstd(w, 0, ddof=1) / np.sqrt(np.maximum(np.isfinite(w).sum(0), 1))
            t = WINDOW * (np.arange(n) + 0.5)
            ax.plot(t, mean, color=ARCH[arch].color, label=ARCH[arch].label, marker="o", ms=2)
            ax.fill_between(t, mean - sem, mean + sem, color=ARCH[arch].color, alpha=0.25, lw=0)
            fig.numbers += [(arch, switch, float(step), m, e, int(k))
                            for step, m, e, k in zip(t, mean, sem, np.isfinite(w).sum(0))]
    axes[0].set(title=f"{ENV[e].label}: from rest, unseen body", xlabel="step", ylabel="COM speed (m/s)")
    fig.suptitle(f"mean ± SEM over {len(actors['dmap'])} seeds × {len(bodies)} IID test bodies", fontsize=8)
    axes[1].axvline(steps // 2, color="k", lw=0.6, ls="--")
    axes[1].set(title="body switched mid-episode (set_morphology)", xlabel="step")
    legend(axes[0])
    return fig


def fig_bodies(ctx):
    """The stock body and three perturbed bodies at σ = 0.5 per env (PyBullet's CPU renderer)."""
    plt = _plt()
    fig, axes = plt.subplots(len(ENV_NAMES), 4, figsize=(8, 1.7 * len(ENV_NAMES)))
    for row, e in zip(axes, ENV_NAMES):
        env = gym.make(ENV[e].gym_id, sigma=0.5, render_mode="rgb_array")
        for col, ax in enumerate(row):
            options = {"morphology": np.zeros(len(ENV[e].names))} if col == 0 else None
            with _quiet_stdout():
                _, info = env.reset(seed=10 * ENV[e].key + col, options=options)
            ax.imshow(env.render())
            ax.set(xticks=[], yticks=[], title="stock" if col == 0 else f"||p|| = {np.linalg.norm(info['morphology']):.2f}")
        row[0].set_ylabel(ENV[e].label)
        env.close()
    return fig


VERDICT_COLORS = {"agree": "#2ca02c", "disagree": "#d62728", "untested": "#dddddd"}


BODY_MARKERS = ("o", "s", "^", "D", "v", "P")   # fig_paper's scatter: one per body, by its place in ENV


def fig_paper(ctx):
    """Ours against the paper: left, each (env, train σ, test σ, arch) that has cells, our mean
    return against the paper's (colour: the arch, marker: the body), with the diagonal and a ±10 %
    band; right, the verdict grid of the four two-arch tables (every env and σ) coloured agree /
    disagree / untested."""
    plt = _plt()
    fig, (ax, grid) = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.5]})
    paper, artifacts, points, drawn = paper_results(), ctx["artifacts"], 0, set()   # drawn: (env, arch)
    marker = {e: BODY_MARKERS[ENV_NAMES.index(e) % len(BODY_MARKERS)] for e in ctx["envs"]}   # whatever --envs' order
    for arch in PAPER_ARCH_ORDER:   # colour: the arch; marker: the body
        for e in ctx["envs"]:
            xy = [(paper[e, sigma, t, arch][0], mean_sem(r)[0])
                  for sigma in ctx["sigmas"] for t in SIGMAS_TEST if (e, sigma, t, arch) in paper
                  if (r := artifacts.results(Point(e, arch, sigma), ctx["seeds"], t, ctx["n_bodies"], ctx["profile"]))]
            if xy:
                ax.scatter(*zip(*xy), s=14, color=ARCH[arch].color, marker=marker[e])
                drawn.add((e, arch))
                points += len(xy)
    if not points:
        raise MissingCells(f"ours against the paper: no evaluated cells of {', '.join(ctx['envs'])} at σ "
                           f"{', '.join(map(str, ctx['sigmas']))} (python dmap.py reproduce --train ... fills them)")
    top = max(c.get_offsets().max() for c in ax.collections) * 1.05
    line = np.array([0.0, top])
    band = ax.fill_between(line, (1 - NEAR_PAPER) * line, (1 + NEAR_PAPER) * line, color="k", alpha=0.08, lw=0,
                           label=f"±{NEAR_PAPER:.0%}")
    ax.plot(line, line, "k--", lw=0.6)
    ax.set(xlim=(min(0, ax.get_xlim()[0]), top), ylim=(min(0, ax.get_ylim()[0]), top), xlabel="the paper's mean return",
           ylabel="our mean return", title=f"Every cell with results ({points}), profile {ctx['profile']}")
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    drawn_envs, drawn_archs = ({key[i] for key in drawn} for i in (0, 1))
    handles = [Patch(color=ARCH[a].color, label=ARCH[a].label) for a in PAPER_ARCH_ORDER if a in drawn_archs]
    bodies = [e for e in ctx["envs"] if e in drawn_envs]
    if len(bodies) > 1:   # colour: the arch; a grey marker: the body
        handles += [Line2D([], [], ls="", marker=marker[e], color="0.4", label=ENV[e].label) for e in bodies]
    ax.legend(handles=handles + [band], fontsize=6, loc="upper left")
    marked = {(e, sigma) for _, e, sigma in paper_marks()}   # the paper's bodies: a body it lacks has no column
    columns = [(e, sigma) for e in ENV_NAMES for sigma in SIGMAS_TRAIN if (e, sigma) in marked]
    rows = []
    for label in PAIR_TABLES:
        table = build_table(label, ctx["artifacts"], ENV_NAMES, SIGMAS_TRAIN, ctx["seeds"], ctx["profile"],
                            ctx["n_bodies"], compare_paper=True)
        rows.append({(v["env"], v["sigma"]): v for v in table["verdicts"]})
    from matplotlib.colors import to_rgb
    colors = [[to_rgb(VERDICT_COLORS[row[c]["agreement"]]) for c in columns] for row in rows]
    grid.imshow(colors, aspect="auto")
    for i, row in enumerate(rows):
        for j, c in enumerate(columns):
            v = row[c]
            grid.text(j, i, (ARCH[v["paper"]].label if v["paper"] else "=") + ("" if not v["n"] else "\n" + (
                ARCH[v["ours"]].label if v["ours"] else "=")), ha="center", va="center", fontsize=5)
    grid.set_xticks(range(len(columns)), [f"{ENV[e].label.replace(' ', chr(10))}\nσ {sigma}" for e, sigma in columns],
                    fontsize=5)
    grid.set_yticks(range(len(rows)), [" vs ".join(ARCH[a].label for a in PAIR_TABLES[label][0])
                                       for label in PAIR_TABLES], fontsize=6)
    counts = {k: sum(v["agreement"] == k for row in rows for v in row.values()) for k in VERDICT_COLORS}
    grid.set_title(f"The paper's verdicts (top) and ours (below; '=': no difference at p < {P_BOLD:g}):\n"
                   + ", ".join(f"{k} {n}" for k, n in counts.items()) + " (green, red, grey)")
    return fig


FIGURE_FUNCS = {"curves": fig_curves, "intensity": fig_intensity, "normalised": fig_normalised,
                "attention": fig_attention, "umap": fig_umap, "limb_sweep": fig_limb_sweep,
                "adaptation": fig_adaptation, "bodies": fig_bodies, "paper": fig_paper}
FIGURES = tuple(FIGURE_FUNCS)


# =============================================================================================
# 14. Benchmarks
# Owns `bench`'s measurements: ratios measured side by side in one run.
# Uses sections 1-10.
# =============================================================================================

def random_batch(env_name, batch_size, device="cpu", generator=None):
    """A batch of the right shapes (benchmarks and tests; training samples the replay buffer)."""
    n_s, n_a, n_p = ENV[env_name].dims
    g = generator

    def obs():
        return {"state": torch.randn(batch_size, n_s, generator=g),
                "prev_action": torch.rand(batch_size, n_a, generator=g) * 2 - 1,
                "history": torch.randn(batch_size, n_s + n_a, T, generator=g),
                "morphology": torch.rand(batch_size, n_p, generator=g) - 0.5}
    batch = {"obs": obs(), "next_obs": obs(), "action": torch.rand(batch_size, n_a, generator=g) * 2 - 1,
             "reward": torch.randn(batch_size, generator=g),
             "done": (torch.rand(batch_size, generator=g) < 0.05).float()}
    return {k: ({kk: vv.to(device) for kk, vv in v.items()} if isinstance(v, dict) else v.to(device))
            for k, v in batch.items()}


def bench_env(steps=3000, block=500, n_resets=20):
    """Our env (history on) vs the stock env: step throughput and reset cost, side by side."""
    lines = []
    for name in ENV_NAMES:
        ours, stock = make_env(name, sigma=0.1), gym.make(ENV[name].stock_id)
        acts = np.random.default_rng(0).uniform(-1, 1, (steps, ours.action_space.shape[0])).astype(np.float32)
        envs = {"ours": ours, "stock": stock}
        step_s, reset_s = {k: 0.0 for k in envs}, {k: 0.0 for k in envs}
        for env in envs.values():
            with _quiet_stdout():
                env.reset(seed=0)
        for start in range(0, steps, block):   # alternate blocks: both see the same machine noise
            for key, env in envs.items():
                for a in acts[start:start + block]:
                    t0 = time.perf_counter()
                    _, _, term, trunc, _ = env.step(a)
                    step_s[key] += time.perf_counter() - t0
                    if term or trunc:
                        env.reset()
        for _ in range(n_resets):              # every reset of ours builds a new body
            for key, env in envs.items():
                t0 = time.perf_counter()
                env.reset()
                reset_s[key] += time.perf_counter() - t0
        rate = {k: steps / v for k, v in step_s.items()}
        ms = {k: 1e3 * v / n_resets for k, v in reset_s.items()}
        lines.append(f"env {name:12s} ours {rate['ours']:7.0f} steps/s  stock {rate['stock']:7.0f} steps/s  "
                     f"ratio {rate['ours'] / rate['stock']:.2f} (target >= 0.85)  "
                     f"reset {ms['ours']:.1f} ms (stock {ms['stock']:.1f} ms, target <= 10 ms)")
        for env in envs.values():
            env.close()
    return lines


def _timed(fn, min_seconds=1.0, warmup=2):
    for _ in range(warmup):
        fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def _interleaved(fns, rounds=9, min_seconds=0.3, warmup=2):
    """{name: calls/s} of each fn, timed in alternating rounds by this process's CPU time, the
    median round of each: a drift in the VM's speed, or a process beside it, hits every fn alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    rates = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            n, t0 = 0, time.process_time()
            while time.process_time() - t0 < min_seconds:
                fn()
                n += 1
            rates[name].append(n / (time.process_time() - t0))
    return {name: float(np.median(r)) for name, r in rates.items()}


def matmul_gflops(n=512):
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n ** 3 * _timed(lambda: a @ b) / 1e9


def bench_conv_fp32(envs=UPDATE_S_BODIES):
    """The fp32 history conv as Conv1d vs banded GEMMs, interleaved, for every encoder arch on each
    path that runs it: its training step (SAC's update, batch 256; RMA phase 2's adapter fit, forward
    + backward, batch rma_batch_size), acting (one sample per env worker) and evaluation (EVAL_BATCH)."""
    lines = []
    for env_name, arch in itertools.product(envs, ENCODER_ARCHS):
        if ARCH[arch].phase2:
            actors = {conv: build_nets(arch, env_name, conv=conv)[0] for conv in CONVS}
            history = random_batch(env_name, TrainConfig.rma_batch_size)["obs"]["history"]
            paths = {"rma fit": {c: (lambda enc=actor.adapter: enc(history).sum().backward())
                                 for c, actor in actors.items()}}
        else:
            sacs = {conv: SAC(arch, env_name, sac_hparams(), conv=conv) for conv in CONVS}
            actors = {conv: sac.actor for conv, sac in sacs.items()}
            batch = random_batch(env_name, TrainConfig.batch_size)
            paths = {"update": {c: functools.partial(sac.update, batch) for c, sac in sacs.items()}}
        actors["banded"].load_state_dict(actors["conv1d"].state_dict())
        for path, b in (("acting", PROFILES[DEFAULT_PROFILE]["num_envs"]), ("eval", EVAL_BATCH)):
            obs = random_batch(env_name, b)["obs"]
            paths[path] = {c: functools.partial(torch.no_grad()(actor), obs) for c, actor in actors.items()}
        for path, fns in paths.items():
            r = _interleaved(fns)
            lines.append(f"conv fp32 {env_name:7s} {arch:4s} {path:7s}: conv1d {r['conv1d']:8.1f}/s, banded "
                         f"{r['banded']:8.1f}/s = {r['banded'] / r['conv1d']:.2f}x")
        lines.append(f"conv fp32 {env_name:7s} {arch:4s}: this CPU's rule picks {default_conv(arch)} "
                     f"(banded where native bf16 is missing, for {', '.join(archs_with('banded'))})")
    return lines


def update_in_fresh_process(env_name, arch, malloc_defaults, n=40):
    """(updates/s, page faults per update) of n SAC updates in a new process."""
    code = ("import json, resource, time, torch, dmap; dmap.init_process(); torch.set_num_threads(1); "
            f"b = dmap.random_batch({env_name!r}, 256); s = dmap.SAC({arch!r}, {env_name!r}, dmap.sac_hparams()); "
            "s.update(b); "
            "f, t = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter(); "
            f"[s.update(b) for _ in range({n})]; "
            f"print(json.dumps([{n} / (time.perf_counter() - t), "
            f"(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f) / {n}]))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                         env={**os.environ, "DMAP_MALLOC_DEFAULTS": "1" if malloc_defaults else "0"}).stdout
    return json.loads(out.splitlines()[-1])


def bench_allocator(env_name, arch):
    """The same update in two fresh processes: glibc's malloc defaults vs keep_freed_memory()."""
    (r0, f0), (r1, f1) = (update_in_fresh_process(env_name, arch, d) for d in (True, False))
    return (f"allocator {env_name} {arch}: glibc defaults {r0:.1f} updates/s ({f0:.0f} page faults per update), "
            f"freed memory kept {r1:.1f} updates/s ({f1:.0f}) -> {r1 / r0:.2f}x")


FLOP_KERNELS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::mkldnn_convolution",
                "aten::convolution_backward")


def kernel_seconds(fn, n=5):
    """Seconds per call of fn spent inside the kernels that do its FLOPs (matmuls, convs), and
    the seconds per call of the same (profiled) calls.

    FLOPs / these seconds is the rate the update would reach with no other op at all: the
    ceiling that removing overhead can approach, set by the kernels themselves."""
    fn()
    with _quiet_stdout(), torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        wall_s = (time.perf_counter() - t0) / n
    return sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in FLOP_KERNELS) / n / 1e6, wall_s


def bench_joint_controllers(env_name="ant", batch_size=256):
    """DMAP's N_A controllers as one bmm vs a Python loop of N_A separate MLPs (forward + backward)."""
    n_s, n_a, _ = ENV[env_name].dims
    sizes = [n_s + n_a + N_V, 32, 32, 2]
    grouped, loop = group_mlp(n_a, sizes), nn.ModuleList([mlp(sizes) for _ in range(n_a)])
    x = torch.randn(n_a, batch_size, sizes[0])

    def run_grouped():
        grouped(x).sum().backward()

    def run_loop():
        torch.stack([net(x[j]) for j, net in enumerate(loop)]).sum().backward()
    g, l = _timed(run_grouped), _timed(run_loop)
    return (f"joint controllers {env_name} ({n_a} joints, batch {batch_size}): batched {g:.0f}/s, "
            f"python loop {l:.0f}/s, speed-up {g / l:.1f}x (target >= 3x)")


def bench_mlp_bf16(env_name="hopper", batch_size=256):
    """The Oracle's twin critics and actor MLP, forward + backward, fp32 against bf16 autocast
    (interleaved): whether bf16 pays beyond the encoders (the bench decides)."""
    sac, batch = SAC("oracle", env_name, sac_hparams()), random_batch(env_name, batch_size)

    def critic(bf16):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            q = sac.critic(pick(batch["obs"], sac.critic), batch["action"])
        q.float().sum().backward()

    def actor(bf16):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            mean, log_std, _ = sac.actor(pick(batch["obs"], sac.actor))
        (mean.float().sum() + log_std.float().sum()).backward()
    r = _interleaved({"critic fp32": lambda: critic(False), "critic bf16": lambda: critic(True),
                      "actor fp32": lambda: actor(False), "actor bf16": lambda: actor(True)})
    return (f"MLPs {env_name} batch {batch_size}, bf16 autocast vs fp32 (forward + backward, interleaved): "
            f"twin critics {r['critic bf16'] / r['critic fp32']:.2f}x, Oracle actor {r['actor bf16'] / r['actor fp32']:.2f}x; "
            "they stay fp32 (bf16 pays off on the encoders' thousands of rows, not on these 256-row MLPs, "
            "and a bf16 Q keeps 8 significant bits: steps of 1 at Q ~ 200, more than a typical TD error)")


def bench_update(envs=("ant", "hopper"), batch_size=256):
    """Updates/s, FLOPs per update and achieved GFLOP/s per arch, beside plain matmul GFLOP/s."""
    from torch.utils.flop_counter import FlopCounterMode
    peak = matmul_gflops()
    lines = [f"matmul 512x512 fp32, {torch.get_num_threads()} thread(s): {peak:.1f} GFLOP/s"]
    for env_name in envs:
        batch = random_batch(env_name, batch_size)
        for arch in (a for a in ARCH_NETS if not ARCH[a].phase2):   # RMA's actor is fitted, not by SAC
            sac = SAC(arch, env_name, sac_hparams())
            with FlopCounterMode(display=False) as counter:
                sac.update(batch)
            flops = counter.get_total_flops()
            rate = _timed(lambda: sac.update(batch))
            kernel_s, profiled_s = kernel_seconds(lambda: sac.update(batch))
            lines.append(f"update {env_name:7s} {arch:7s} {rate:7.1f} updates/s  {flops / 1e9:6.2f} GFLOP/update  "
                         f"{flops * rate / 1e9:6.1f} GFLOP/s = {flops * rate / 1e9 / peak:4.0%} of matmul (target >= 50%); "
                         f"{kernel_s / profiled_s:4.0%} of the time in matmul/conv kernels, which run at "
                         f"{flops / kernel_s / 1e9 / peak:4.0%} of matmul")
            if ARCH[arch].bf16 and native_bf16():
                bf16 = SAC(arch, env_name, sac_hparams(), precision="bf16")
                r = _interleaved({"fp32": lambda: sac.update(batch), "bf16": lambda: bf16.update(batch)})
                lines.append(f"update {env_name:7s} {arch:7s} bf16 encoder: {r['bf16']:7.1f} updates/s = "
                             f"{r['bf16'] / r['fp32']:.2f}x fp32 ({r['fp32']:.1f}/s; interleaved rounds, "
                             f"medians; target >= {ARCH[arch].bf16_target}x)")
    lines += bench_conv_fp32() + [bench_joint_controllers(), bench_mlp_bf16()]
    return lines + [bench_allocator(env_name, arch) for env_name, arch in (("hopper", "tcn"), ("hopper", "dmap"))]


def bench_train(steps=3000, learning_starts=1000):
    """Whole training runs on hopper: env steps/s of ours (simple, dmap) and of SB3's SAC."""
    lines, ours = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        # hopper samples by priority (the paper's setting); SB3 samples uniformly, hence the extra run
        runs = [("simple", 1.0, True, "fp32", None), ("simple", 0.1, True, "fp32", None),
                ("simple", 1.0, False, "fp32", None)] + [
            ("dmap", utd, True, p, conv) for utd in (1.0, 0.25) for p, conv in
            (("fp32", "conv1d"), ("fp32", "banded"), ("bf16", "conv1d")) if p == "fp32" or native_bf16()]
        for run in runs:
            arch, utd, prioritized, precision, conv = run
            cfg = TrainConfig.for_cell(Cell("hopper", arch, 0.1, 0), "quick", env_steps=steps,
                                       learning_starts=learning_starts, utd=utd, prioritized=prioritized,
                                       log_every=steps, checkpoint_every=10 * steps, precision=precision, conv=conv)
            d = train(cfg, Path(tmp) / "-".join(map(str, run)), device="cpu", threads=1, progress=False,
                      log=lambda *_: None)
            ours[run] = rate = steps / json.loads(Artifacts.files(d).meta.read_text())["wall_s"]
            target = {"bf16": 1.8, "banded": 1.25}.get("bf16" if precision == "bf16" else conv)
            versus = (f"; {rate / ours[arch, utd, prioritized, 'fp32', 'conv1d']:.2f}x the fp32 Conv1d "
                      f"(target >= {target}x)" if target else "")
            lines.append(f"train hopper ours {arch:6s} UTD {utd:<4} {precision} {conv or '':6s} {rate:6.0f} env "
                         f"steps/s ({'prioritised' if prioritized else 'uniform'} replay, {steps} steps, "
                         f"{cfg.num_envs} env workers, updates from step {learning_starts}){versus}")
    try:
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return lines + ["stable-baselines3 is not installed (pip install stable-baselines3): no SB3 comparison"]
    for utd in (1.0, 0.1):
        model = SB3SAC("MlpPolicy", gym.make(ENV["hopper"].gym_id, sigma=0.1), learning_rate=TrainConfig.lr,
                       buffer_size=ENV["hopper"].replay_size, learning_starts=learning_starts,
                       batch_size=TrainConfig.batch_size, tau=TrainConfig.tau, gamma=TrainConfig.gamma,
                       train_freq=round(1 / utd), gradient_steps=1, policy_kwargs={"net_arch": [256, 256]},
                       seed=0, device="cpu")
        t0 = time.perf_counter()
        with _quiet_stdout():
            model.learn(total_timesteps=steps)
        rate = steps / (time.perf_counter() - t0)
        versus = f"ours/SB3 = {ours['simple', utd, True, 'fp32', None] / rate:.2f}x"
        if utd == 1.0:
            versus += (f" (aim >= 1.5x), with uniform replay like SB3's "
                       f"{ours['simple', utd, False, 'fp32', None] / rate:.2f}x")
        lines.append(f"train hopper SB3  simple UTD {utd:<4} {rate:6.0f} env steps/s; {versus}")
    # At UTD 1 the update is most of a step, so its ratio roughly bounds the whole run's ratio.
    sb3_rate = _timed(lambda: model.train(gradient_steps=20, batch_size=TrainConfig.batch_size)) * 20
    sac, batch = SAC("simple", "hopper", sac_hparams()), random_batch("hopper", TrainConfig.batch_size)
    ours_rate = _timed(lambda: sac.update(batch))
    lines.append(f"update alone, hopper simple: ours SAC.update {ours_rate:.0f}/s (ready batch), SB3 train() "
                 f"{sb3_rate:.0f}/s (with its uniform sampling) -> {ours_rate / sb3_rate:.2f}x")
    return lines


def bench_eval(env_name="half_cheetah", n_bodies=100, steps=1000):
    """100 bodies x 1000 steps: the batched evaluator vs one body at a time (B = 1 policy calls).

    Half Cheetah never terminates early, so both do exactly n_bodies x steps env steps."""
    torch.manual_seed(0)
    actor = build_nets("dmap", env_name)[0].eval().requires_grad_(False)
    bodies = load_testset(env_name, 0.3)[0][:n_bodies]
    t0 = time.perf_counter()
    for chunk in body_chunks(n_bodies):
        evaluate_bodies(actor, env_name, bodies[chunk], range(n_bodies)[chunk], max_episode_steps=steps)
    batched = n_bodies * steps / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for i in range(n_bodies):
        evaluate_bodies(actor, env_name, bodies[i:i + 1], [i], batch=1, max_episode_steps=steps)
    single = n_bodies * steps / (time.perf_counter() - t0)
    return [f"eval {env_name} dmap, {n_bodies} bodies x {steps} steps, one process: batched {batched:.0f} env "
            f"steps/s, one body at a time {single:.0f} env steps/s, ratio {batched / single:.2f}x (target >= 1.5x)"]


def bench_grid_jobs(root):
    """reproduce --train on the tiny smoke grid with --jobs 1 and --jobs 2 (wall clock)."""
    cells = [("hopper", a, 0.3, k) for a in ("simple", "oracle") for k in (0, 1)]
    wall = {}
    for jobs in (1, 2):
        t0 = time.perf_counter()
        run_grid(Artifacts(Path(root) / f"jobs{jobs}"), cells, "smoke", 3, jobs, True, log=lambda *_: None)
        wall[jobs] = time.perf_counter() - t0
    return [f"reproduce --train tiny smoke grid ({len(cells)} cells, 3 test bodies): --jobs 1 {wall[1]:.1f} s, "
            f"--jobs 2 {wall[2]:.1f} s, speed-up {wall[1] / wall[2]:.2f}x (target >= 1.7x)"]


# =============================================================================================
# 15. Command line
# Owns the click commands; each one validates its input, then calls the sections above.
# Uses sections 1-14.
# =============================================================================================

class Cli(click.Group):
    """Bad input (DmapError) becomes one line `Error: ...` and exit code 1, never a traceback."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except DmapError as e:
            raise click.ClickException(str(e)) from None
        except Interrupted as e:
            click.echo(str(e), err=True)
            ctx.exit(128 + e.signum)
        except OSError as e:   # a read-only or full disk, a missing mount: what and where, not a traceback
            where = f"{e.filename}: " if e.filename else ""
            hint = ("check that the directory is writable, or point --artifacts / --out elsewhere"
                    if isinstance(e, PermissionError) or e.errno in (errno.EROFS, errno.ENOSPC, errno.EDQUOT)
                    else "a file missing or changed while this ran, e.g. a cell retrained at the same time? "
                         "Rerun the command")
            raise click.ClickException(f"{where}{e.strerror or e} ({hint})") from None


MAX_LIST = 10_000   # seeds in one --seeds range: a typo like 0-1000000000 is an error, not a hang


def _list(text, cast, allowed=None, what="value"):
    items = [x.strip() for x in text.split(",")]
    if any(items) and not all(items):   # "0.3,,0.5": a typo, not a shorter list
        raise DmapError(f"empty item in the {what} list {text!r}")
    items = [x for x in items if x]
    out = []
    for x in items:
        if cast is int:
            bounds = x.split("-")
            if not (len(bounds) <= 2 and all(b.isascii() and b.isdigit() for b in bounds)) \
                    or int(bounds[0]) > int(bounds[-1]):
                raise DmapError(f"bad {what} {x!r}: give non-negative integers, a range like 0-4 or a list like 0,1,2")
            if int(bounds[-1]) - int(bounds[0]) >= MAX_LIST:
                raise DmapError(f"{what} range {x!r} is longer than {MAX_LIST}")
            out += list(range(int(bounds[0]), int(bounds[-1]) + 1))
            continue
        try:
            v = cast(x)
        except ValueError:
            raise DmapError(f"bad {what} {x!r}") from None
        if allowed is not None and v not in allowed:
            raise DmapError(f"unknown {what} {x!r}: choose from {', '.join(map(str, allowed))}")
        out.append(v)
    if not out:
        raise DmapError(f"empty list of {what}s")
    return list(dict.fromkeys(out))   # 0,0 or 0-2,1 would run a cell twice


def check_artifacts(artifacts, hint=""):
    """A command that reads cached cells needs their directory (ARTIFACTS_OPTION refuses '')."""
    if not Path(artifacts).is_dir():
        raise DmapError(f"--artifacts {artifacts!r} does not exist: give the directory of the cached cells{hint}")
    return artifacts


PROFILE_OPTION = click.option("--profile", type=click.Choice(tuple(PROFILES)), default=DEFAULT_PROFILE,
                              show_default=True)
TESTSET_OPTION = click.option("--testset", type=click.Choice(TESTSETS), default="ours", show_default=True,
                              help="Our own test bodies, or the paper's (the authors' released bodies; their "
                                   "eval files are their own).")


def _nonempty_artifacts(ctx, param, value):
    if not value:   # '' would be the working directory: cells scattered where the command ran
        raise DmapError("--artifacts is empty: give the directory of the cached cells")
    return value


ARTIFACTS_OPTION = click.option("--artifacts", type=click.Path(file_okay=False), show_default=True,
                                default=lambda: os.environ.get("DMAP_ARTIFACTS", str(ROOT / "artifacts")),
                                callback=_nonempty_artifacts,
                                help="Root of the cached cells (a directory every worker sees).")


@click.group(cls=Cli, context_settings={"help_option_names": ["-h", "--help"],
                                                "max_content_width": 100, "terminal_width": 100})
def cli():
    """DMAP (NeurIPS 2022) and its baselines on morphology-perturbed PyBullet bodies."""
    init_process()


@cli.command("import-paper")
@click.option("--from", "repo_dir", required=True, type=click.Path(exists=True, file_okay=False),
              help="A checkout of the authors' repository (amathislab/dmap).")
@click.option("--commit", help="Its commit (default: read from its .git).")
def import_paper(repo_dir, commit):
    """Read the authors' test bodies and per-body returns into artifacts/ (the `paper` test set).

    Example: python dmap.py import-paper --from ../dmap   (a git clone of amathislab/dmap)
    """
    if commit is None:
        out = subprocess.run(["git", "-C", repo_dir, "rev-parse", "HEAD"], capture_output=True, text=True)
        if out.returncode:
            raise DmapError(f"{repo_dir} is not a git checkout: give its commit with --commit")
        commit = out.stdout.strip()
    import_authors(repo_dir, commit, log=click.echo)


@cli.command()
@click.option("--force", is_flag=True, help="Regenerate the existing test sets too (the same generator: the same bodies).")
def testsets(force):
    """Generate the fixed held-out test bodies that are missing (refuses to overwrite).

    Example: python dmap.py testsets --force
    """
    for path in write_testsets(force=force):
        click.echo(f"wrote {path.relative_to(ROOT)}")


# Torch threads of one `train`: 1. Two threads gained ~15 % alone on 2 cores (simple hopper UTD 1: 124
# vs 108 env steps/s) but crawl beside any other busy process (a smoke run 2 s -> 33-39 s), and a
# grid runs one cell per core anyway. Runs are bit-identical for a fixed thread count.
DEFAULT_THREADS = 1


def _train_options(fn):
    """One --<key> option per TrainConfig option field (its help text, type and choices)."""
    for option in reversed(TrainConfig.options()):
        fn = option(fn)
    return fn


@cli.command("train")
@click.option("--env", "env_name", required=True, help=f"One of {', '.join(ENV_NAMES)}.")
@click.option("--arch", required=True, help=f"One of {', '.join(TRAINABLE)}.")
@click.option("--sigma", type=float, default=DEFAULT_SIGMA, show_default=True, help="Training perturbation sigma.")
@click.option("--seed", type=int, default=0, show_default=True)
@PROFILE_OPTION
@_train_options
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--threads", type=int, default=DEFAULT_THREADS, show_default=True, help="Torch threads.")
@click.option("--force", is_flag=True, help="Retrain even if the cell exists (or has another config).")
@ARTIFACTS_OPTION
def train_command(env_name, arch, sigma, seed, profile, device, threads, force, artifacts, **overrides):
    """Train one cell (SAC; RMA: phase 2 on its Oracle); resumes from its checkpoint, skips it when done.

    Example: python dmap.py train --env hopper --arch dmap --sigma 0.3 --seed 0 --profile smoke
    """
    cfg = config_to_train(Artifacts(artifacts), Cell(env_name, check_trainable(arch), sigma, seed), profile,
                          pick_device(device), force, click.echo, **overrides)
    train(cfg, artifacts, device=device, threads=threads, force=force, log=click.echo)


def _eval_options(fn):
    """The options `eval` and `ablate` share: one trained cell and where to test it."""
    for option in reversed([
            click.option("--env", "env_name", required=True, help=f"One of {', '.join(ENV_NAMES)}."),
            click.option("--sigma", type=float, default=DEFAULT_SIGMA, show_default=True, help="Training sigma."),
            click.option("--seed", type=int, default=0, show_default=True),
            click.option("--test-sigma", "test_sigmas", default=",".join(map(str, SIGMAS_TEST)), show_default=True),
            click.option("--bodies", "n_bodies", type=click.IntRange(1, TESTSET_SIZE), default=TESTSET_SIZE,
                         show_default=True, help="Evaluate the first N test bodies only."),
            click.option("--jobs", type=int, default=1, show_default=True, help="Worker processes."),
            click.option("--force", is_flag=True, help="Re-evaluate what is already evaluated."),
            TESTSET_OPTION, ARTIFACTS_OPTION]):
        fn = option(fn)
    return fn


def _evaluate(env_name, arch, sigma, seed, test_sigmas, n_bodies, jobs, force, testset, artifacts):
    check_env_name(env_name)
    check_artifacts(artifacts)
    test_sigmas = _list(test_sigmas, float, SIGMAS_TEST, "test sigma")
    written = evaluate_cell(artifacts, Cell(env_name, arch, sigma, seed), test_sigmas, jobs, force, n_bodies,
                            log=click.echo, testset=testset)
    if not written:
        click.echo("already evaluated on every test sigma asked (--force re-evaluates)")


@cli.command("eval")
@click.option("--arch", required=True, type=click.Choice(TRAINABLE))
@_eval_options
def eval_command(arch, **kw):
    """Zero-shot evaluation of a trained cell on the fixed test bodies (deterministic actions).

    Example: python dmap.py eval --env hopper --arch dmap --sigma 0.3 --seed 0 --test-sigma 0.3,0.7
    """
    _evaluate(arch=arch, **kw)


@cli.command()
@_eval_options
def ablate(**kw):
    """DMAP-ne: evaluate a trained DMAP cell with every encoding e_j zeroed (stored as dmap-ne).

    Example: python dmap.py ablate --env hopper --sigma 0.3 --seed 0
    """
    for arch in archs_with("ablate"):
        _evaluate(arch=arch, **kw)


@cli.command()
@click.option("--bodies", "n_bodies", type=click.IntRange(0, TESTSET_SIZE), default=VERIFY_BODIES,
              show_default=True, help="Test bodies re-evaluated per eval file (0: the checksums only).")
@click.option("--jobs", type=int, default=lambda: os.cpu_count() or 1, show_default="the CPU count",
              help="Eval files re-evaluated in parallel.")
@ARTIFACTS_OPTION
def verify(n_bodies, jobs, artifacts):
    """Check the cached results: every checksum chain, then a few bodies of each eval file again.

    Checksums: the test sets; policy.pt against meta.json; each eval file against its cell, its
    test set, the policy in the cell and its own numbers (results_sha256). Then the first
    --bodies test bodies of every eval file are evaluated again and compared with the stored
    returns. On the CPU model that wrote the file (its `machine` field) they must be equal bit
    for bit. Another CPU rounds differently in MKL / oneDNN and a chaotic episode can diverge (a
    Hopper that falls on one CPU hops on another), so there the rule is statistical: a
    one-sample t-test on the per-body differences, consistent unless p < 0.001. Exit 1 on any
    failure.

    Example: python dmap.py verify --bodies 5
    """
    check_artifacts(artifacts)
    check_positive("jobs", jobs)
    t0 = time.perf_counter()
    problems, files = verify_integrity(artifacts)
    for line in problems:
        click.echo(f"FAIL: {line}", err=True)
    click.echo(f"checksums: {len(files)} eval files of {len({c for c, *_ in files})} cells pass, "
               f"{len(problems)} problems")
    failed = len(problems)
    if n_bodies:
        tasks = [(artifacts, *file, n_bodies) for file in files]
        with _progress(True, len(tasks), "re-evaluating") as bar:
            for ok, line in _imap_chunks(_reevaluate, tasks, jobs):
                click.echo(line if ok else f"FAIL: {line}", err=not ok)
                failed += not ok
                if bar is not None:
                    bar.update(1)
    click.echo(f"verify: {failed} failure(s), {time.perf_counter() - t0:.0f} s")
    if failed:
        raise DmapError(f"verify found {failed} failure(s) (lines starting FAIL above)")


@cli.command("cells")
@click.option("--format", "fmt", type=click.Choice(["md", "csv"]), default="md", show_default=True)
@ARTIFACTS_OPTION
def cells_command(fmt, artifacts):
    """Every cached cell: its profile, env steps and updates, wall time, CPU, precision and conv
    (from its meta.json), how far a stopped run got, and where it is evaluated.

    Example: python dmap.py cells --format csv > cells.csv
    """
    check_artifacts(artifacts)
    click.echo(render_cells(cell_rows(Artifacts(artifacts)), fmt), nl=False)


def _print_and_write_tables(tables, formats, out, out_given, compare_paper):
    """Print each table (md) and write it in every format, then the scorecard of the two-arch
    tables' verdicts; returns why out was not writable (None: written). Read-only artifacts (a
    shared or mounted copy) are printed only, but a directory the user named must take them."""
    unwritable = None

    def write(name, text):
        nonlocal unwritable
        if unwritable is None:
            try:
                write_atomic(out / name, text)
            except OSError as e:
                if out_given:
                    raise
                unwritable = e.strerror or str(e)
    for label, table in tables.items():
        for fmt in formats:
            write(f"{label.split(':')[1]}.{fmt}", render_table(table, fmt))
        click.echo("\n" + render_table(table, "md"))
    if compare_paper and any("verdicts" in t for t in tables.values()):
        for fmt in set(formats) & {"md", "csv"}:
            write(f"verdicts.{fmt}", render_verdicts(tables.values(), fmt))
        click.echo("\n" + render_verdicts(tables.values(), "md"))
    return unwritable


@cli.command()
@PROFILE_OPTION
@click.option("--envs", default=",".join(ENV_NAMES), show_default=True)
@click.option("--archs", default=",".join(ARCHS), show_default=True)
@click.option("--sigmas", default=",".join(map(str, SIGMAS_TRAIN)), show_default=True)
@click.option("--seeds", default="0-4", show_default=True, help="A range 0-4 or a list 0,1,2.")
@click.option("--train/--no-train", "train_missing", default=False, show_default=True,
              help="Train and evaluate the missing cells (else: evaluate what is trained, print the rest).")
@click.option("--jobs", type=int, default=1, show_default=True, help="Cells in parallel (local executor).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--address", help="Ray cluster address (ray executor): 'auto', host:port, or 'local' (default).")
@click.option("--cpus-per-cell", type=int, default=1, show_default=True, help="Ray CPUs reserved per cell.")
@click.option("--bodies", "n_bodies", type=click.IntRange(1, TESTSET_SIZE), default=TESTSET_SIZE,
              show_default=True, help="Test bodies per test set (fewer: a quick look, its own cells).")
@click.option("--format", "formats", default="md,tex,csv", show_default=True)
@click.option("--tables", help="Comma-separated labels. Default: every table of the asked --sigmas (a train "
              "σ's OOD table only where that σ is asked).")
@click.option("--compare-paper", is_flag=True, help="Print the paper's mean ± SEM beside each cell and its verdicts "
              "under the two-arch tables, then all of them in one scorecard (verdicts.md, verdicts.csv); with "
              "--testset paper: ours against its returns body by body.")
@click.option("--out", type=click.Path(file_okay=False), help="Where the table files go. Default: <artifacts>/tables "
              "(<artifacts>/tables/paper with --testset paper).")
@TESTSET_OPTION
@ARTIFACTS_OPTION
def reproduce(profile, envs, archs, sigmas, seeds, train_missing, jobs, executor, address, cpus_per_cell,
              n_bodies, formats, tables, compare_paper, out, testset, artifacts):
    """Rebuild every paper table from the cached cells; --train fills the missing ones first.

    Example: python dmap.py reproduce --envs hopper --sigmas 0.3 --seeds 0-2 --train --jobs 2
    """
    envs = _list(envs, str, ENV_NAMES, "env")
    archs = _list(archs, str, ARCHS, "arch")
    sigmas = _list(sigmas, float, SIGMAS_TRAIN, "sigma")
    seeds = _list(seeds, int, what="seed")
    formats = _list(formats, str, FORMATS, "format")
    labels = _list(tables, str, TABLES, "table") if tables else tables_of(sigmas)
    check_positive("jobs", jobs)
    if executor == "local" and address is not None:
        raise DmapError("--address is the Ray cluster's: it needs --executor ray")
    if executor == "ray" and jobs != 1:
        raise DmapError("--jobs is the local executor's: Ray runs every cell it has CPUs for (--cpus-per-cell each)")
    if not train_missing:
        check_artifacts(artifacts, " (or add --train to create it and train into it)")
    report = reproduce_grid(artifacts, envs, archs, sigmas, seeds, profile, n_bodies, train_missing, jobs, executor,
                            address, cpus_per_cell, labels, compare_paper, log=click.echo, testset=testset)
    out_given = out is not None
    out = Path(out) if out_given else Path(artifacts) / "tables" / ("" if testset == "ours" else testset)
    unwritable = _print_and_write_tables(report.tables, formats, out, out_given, compare_paper)
    if report.missing and not train_missing:
        click.echo(f"{len(report.missing)} cells are missing (shown as {MISSING}), about {report.missing_cpu_h:.1f} "
                   "CPU-hours. To fill them: python dmap.py reproduce --train --jobs N (same options)")
    click.echo(f"tables written to {out}" if unwritable is None else
               f"note: tables printed only, {out} is not writable ({unwritable}); --out DIR writes them elsewhere")
    for cell, problem in report.broken.items():
        source = cell.source
        click.echo(f"broken: {cell.label}: {problem}\n  to retrain it: python dmap.py train --env {source.env} "
                   f"--arch {source.arch} --sigma {source.sigma} --seed {source.seed} --profile {profile} --force "
                   f"--artifacts {artifacts}", err=True)
    if report.failed:
        for cell, error in report.failed.items():
            click.echo(f"failed: {cell.label}: {error}", err=True)
        raise DmapError(f"{len(report.failed)} of {len(report.todo)} cells failed (listed above); rerun to retry them"
                        + (f"; {len(report.broken)} broken" if report.broken else ""))
    if report.broken:
        raise DmapError(f"{len(report.broken)} cells are broken (listed above, shown as {MISSING}): "
                        "reproduce never retrains a trained cell; `train --force` does")


@cli.command()
@click.option("--which", default=",".join(FIGURES), show_default=True)
@PROFILE_OPTION
@click.option("--envs", default="hopper", show_default=True)
@click.option("--sigmas", default="0.3", show_default=True, help="Training sigmas (the first one for the "
              "attention, UMAP and adaptation analyses; limb_sweep draws a panel for each).")
@click.option("--seeds", default="0-2", show_default=True)
@click.option("--bodies", "n_bodies", type=click.IntRange(1, TESTSET_SIZE), default=TESTSET_SIZE, show_default=True,
              help="Test bodies per test set of the tables' figures (eval files of that size; the analyses run --analysis-bodies).")
@click.option("--analysis-bodies", type=click.IntRange(1, TESTSET_SIZE), default=ANALYSIS_BODIES, show_default=True,
              help="IID test bodies per seed that the attention, UMAP and adaptation analyses run (100: all).")
@click.option("--episode-steps", type=click.IntRange(WINDOW, MAX_EPISODE_STEPS), default=MAX_EPISODE_STEPS,
              show_default=True, help="Episode length of the analyses that run the policies.")
@click.option("--sweep-points", type=click.IntRange(2, 21), default=6, show_default=True)
@click.option("--out", type=click.Path(file_okay=False), help="Default: <artifacts>/figures.")
@click.option("--strict", is_flag=True, help="Fail when a figure that needs Ant cells (limb_sweep) cannot be built.")
@click.option("--partial", is_flag=True, help="Draw curves, intensity and normalised from the cells there are, "
              "each missing cell named in a footnote (while a grid is being trained); without it such a "
              "figure is not written.")
@ARTIFACTS_OPTION
def figures(which, profile, envs, sigmas, seeds, n_bodies, analysis_bodies, episode_steps, sweep_points, out, strict,
            partial, artifacts):
    """Build the paper's figures (PNG + PDF) from the cached cells; lists what is missing.

    Example: python dmap.py figures --envs hopper --sigmas 0.3 --seeds 0-2 --which curves,attention
    """
    ctx = {"artifacts": Artifacts(check_artifacts(artifacts)), "profile": profile, "envs": _list(envs, str, ENV_NAMES, "env"),
           "sigmas": _list(sigmas, float, SIGMAS_TRAIN, "sigma"), "seeds": _list(seeds, int, what="seed"),
           "n_bodies": n_bodies, "analysis_bodies": analysis_bodies, "episode_steps": episode_steps,
           "sweep_points": sweep_points, "log": click.echo, "partial": partial, "gaps": {}}
    out = Path(out or Path(artifacts) / "figures")
    torch.set_num_threads(1)
    failed, names = [], _list(which, str, FIGURES, "figure")
    for i, name in enumerate(names, 1):
        t0 = time.perf_counter()
        click.echo(f"[{i}/{len(names)}] {name}: building ...")
        try:
            save_figure(FIGURE_FUNCS[name](ctx), out, name)
            gaps = "".join(f", {len(cells)} cells missing ({what}: named in its footnote)" for what, cells in ctx["gaps"].items())
            ctx["gaps"].clear()
            click.echo(f"[{i}/{len(names)}] {name}: wrote {out / name}.png and .pdf ({time.perf_counter() - t0:.0f} s){gaps}")
        except MissingCells as e:
            if name in NEEDS_ANT and not strict:
                click.echo(f"[{i}/{len(names)}] {name}: skipped, it needs Ant cells: {e} (--strict makes this an error)")
                continue
            failed.append(name)
            click.echo(f"[{i}/{len(names)}] {name}: not built, {e}", err=True)
    if failed:
        raise DmapError(f"{len(failed)} figure(s) not built ({', '.join(failed)}): their cells are missing")


@cli.command()
@click.option("--what", type=click.Choice(["env", "update", "train", "eval"]), default="env", show_default=True)
@click.option("--steps", type=click.IntRange(min=1), default=3000, show_default=True,
              help="Env steps per env (--what env) or per run (--what train).")
def bench(what, steps):
    """Measure the hot paths side by side in one run and print the ratios.

    env, update and eval run on one core; train and the --jobs comparison of eval use the machine.
    Example: python dmap.py bench --what update
    """
    torch.set_num_threads(1)
    if what == "train":
        lines = bench_train(steps=steps)
    else:
        all_cores = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(all_cores)})  # one core, as stated
        lines = {"env": lambda: bench_env(steps=steps), "update": bench_update, "eval": bench_eval}[what]()
        os.sched_setaffinity(0, all_cores)
        if what == "eval":
            with tempfile.TemporaryDirectory() as tmp:
                lines += bench_grid_jobs(tmp)
    click.echo(f"machine: {os.cpu_count()} cores, torch {torch.__version__}, 1 torch thread per process")
    for line in lines:
        click.echo(line)


@cli.command()
@click.option("--env", "env_name", type=click.Choice(ENV_NAMES), default="ant", show_default=True)
def describe(env_name):
    """Print every arch's networks and parameter counts for one env.

    Example: python dmap.py describe --env ant
    """
    n_s, n_a, n_p = ENV[env_name].dims
    click.echo(f"{env_name}: N_S={n_s} N_A={n_a} morphology={n_p} history C x T = {n_s + n_a} x {T}")
    for arch in ARCH_NETS:
        actor, critic = build_nets(arch, env_name)
        click.echo(f"{arch:7s} actor {n_params(actor):7d} params ({n_params(actor, True):7d} trainable), "
                   f"reads {', '.join(actor.inputs)}; twin critic {n_params(critic):7d} params, "
                   f"reads {', '.join(critic.inputs)} + action")
    for arch in archs_with("ablate"):
        click.echo(f"{arch}: the {ARCH[arch].weights_of} actor with every encoding e_j set to zero (no extra parameters)")


if __name__ == "__main__":
    cli()
