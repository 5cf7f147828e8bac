"""Tests of dmap.py, grouped in the order of its sections (smoke budgets only)."""
import copy
import csv as csv_module
import dataclasses
import functools
import hashlib
import importlib.util
import io
import json
import multiprocessing as mp
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import types

from pathlib import Path

import click
import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn
from gymnasium.utils.env_checker import check_env

import dmap

ENVS = dmap.ENV_NAMES
dmap.init_process()   # what every CLI command does first (malloc settings)


def run_cli(*args, **kw):
    return subprocess.run([sys.executable, dmap.__file__, *args], capture_output=True, text=True,
                          timeout=300, **kw)


def run_here(*args):
    """The CLI in this process (click's runner), for bad input and --help: the same Cli group as
    run_cli without a fresh interpreter's ~3 s of imports. An exception the CLI did not turn into
    one line is raised here, as a traceback would have been printed."""
    from click.testing import CliRunner
    threads = torch.get_num_threads()
    try:
        r = CliRunner().invoke(dmap.cli, list(args), prog_name="dmap.py")
    finally:
        torch.set_num_threads(threads)
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return subprocess.CompletedProcess(args, r.exit_code, r.stdout, r.stderr)


# ---------------------------------------------------------------------------------------------
# 1. Constants and the records of the bodies and archs
# ---------------------------------------------------------------------------------------------

def test_the_file_reads_top_down_each_function_after_what_it_calls():
    """The module docstring's promise, checked on the syntax tree: a top-level function or class
    uses no top-level function or class defined below it, but for the pairs the docstring names."""
    import ast
    tree = ast.parse(Path(dmap.__file__).read_text())
    line = {n.name: n.lineno for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    ahead = set()
    for n in tree.body:
        if isinstance(n, (ast.FunctionDef, ast.ClassDef)):
            names = [x for x in ast.walk(n) if isinstance(x, ast.Name)]
            local = {a.arg for x in ast.walk(n) if isinstance(x, ast.arguments)
                     for a in x.posonlyargs + x.args + x.kwonlyargs + [x.vararg, x.kwarg] if a}
            local |= {x.id for x in names if isinstance(x.ctx, ast.Store)}   # a parameter may share a name
            ahead |= {(n.name, x.id) for x in names if x.id not in local and line.get(x.id, 0) > n.lineno}
    assert ahead == {("Cell", "Point"), ("check_policy_file", "Artifacts"), ("train_rma", "train")}


def test_every_body_and_arch_is_one_record_that_every_table_reads():
    keys = [spec.key for spec in dmap.ENV.values()]
    assert sorted(keys) == list(range(len(keys)))   # the test sets' streams: fixed, unique
    for env_name, spec in dmap.ENV.items():
        assert dmap.ENV_CLASSES[env_name].env_name == env_name and spec.gym_id in gym.registry
        assert spec.dims == (len(spec.state_names), len(spec.action_names), len(spec.names))
        assert gym.make(spec.gym_id).observation_space.shape == (spec.dims[0],)
        for arch in dmap.TRAINABLE:   # a body with no table entry of its own is still priced
            assert dmap._train_cpu_s(dmap.Cell(env_name, arch, 0.3, 0), "medium") > 0
    assert dmap.ENV["ant"].replay_size == 1_000_000 and not dmap.ENV["ant"].prioritized
    assert all(s.replay_size == 300_000 and s.prioritized for e, s in dmap.ENV.items() if e != "ant")
    # the measured update times come back exactly on the bodies they were measured on
    for arch, spec in dmap.ARCH.items():
        if spec.update_s:
            assert (dmap._update_s(arch, "hopper"), dmap._update_s(arch, "ant")) == pytest.approx(spec.update_s)
    assert dmap.PAPER_ARCH_ORDER == ("rma", "dmap", "dmap-ne", "tcn", "oracle", "simple")   # the paper's columns
    assert set(dmap.TRAINABLE) == set(dmap.ARCH_NETS) and dmap.ENCODER_ARCHS == ("tcn", "rma", "dmap")
    ne, rma = dmap.Cell("hopper", "dmap-ne", 0.3, 1), dmap.Cell("hopper", "rma", 0.3, 1)
    assert ne.source.arch == "dmap" and ne.needs is None and ne.trains == (ne.source,)
    assert rma.source == rma and rma.needs.arch == "oracle" and rma.trains == (rma.needs, rma)
    assert dmap.Cell("hopper", "tcn", 0.3, 1).point.seed(2) == dmap.Cell("hopper", "tcn", 0.3, 2)
    with pytest.raises(dmap.DmapError, match="it is a DMAP cell evaluated by `python dmap.py ablate`"):
        dmap.check_trainable("dmap-ne")
    with pytest.raises(ValueError, match="a SAC-trained arch needs update_s"):   # else `reproduce` could not price it
        dmap.ArchSpec("New", "#000000", 6)
    with pytest.raises(ValueError, match="a bf16 arch needs bf16_target"):      # else `bench` has no target
        dmap.ArchSpec("New", "#000000", 6, bf16=True, update_s=(0.01, 0.02))


def test_a_new_body_is_one_record(monkeypatch):
    """A record over a stock robot is a working env: its classes, sampling, floor and rule follow."""
    spec = dataclasses.replace(dmap.ENV["half_cheetah"], label="Cheetah B", key=len(dmap.ENV),
                               gym_id="dmap/CheetahB-v0", upright=True)
    monkeypatch.setitem(dmap.ENV, "cheetah_b", spec)
    cls = dmap.morph_env_class("cheetah_b")
    assert cls.__name__ == "CheetahBMorphEnv" and cls.robot_class.upright
    assert dmap.ENV_CLASSES["walker"].__name__ == "WalkerMorphEnv" and not dmap.ENV_CLASSES["ant"].robot_class.upright
    env = cls(sigma=0.7)
    obs, info = env.reset(seed=3)
    limbs = [spec.names.index(n) for n in spec.floor[0]]
    assert obs.shape == (spec.dims[0],) and info["morphology"][limbs].min() >= -0.3
    assert env.step(np.zeros(spec.dims[1], np.float32))[4]["morphology"].shape == (spec.dims[2],)
    with pytest.raises(dmap.DmapError, match=r"cheetah_b_sigma0.3.json is missing.*`python dmap.py testsets`"):
        dmap.load_testset("cheetah_b", 0.3)          # its own test bodies are made, not restored
    with pytest.raises(dmap.DmapError, match="the authors' release has the paper's four bodies only"):
        dmap.load_testset("cheetah_b", 0.3, "paper")


# ---------------------------------------------------------------------------------------------
# 2-3. I/O helpers, morphology and environments
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("env_name", ENVS)
def test_check_env_passes(env_name):
    check_env(gym.make(dmap.ENV[env_name].gym_id, sigma=0.3).unwrapped, skip_render_check=False)
    check_env(dmap.make_env(env_name, sigma=0.3), skip_render_check=True)


@pytest.mark.parametrize("env_name", ENVS)
def test_zero_perturbation_replays_stock_env(env_name):
    """1000 steps of fixed random actions (resets included) match the stock env exactly."""
    ours, stock = gym.make(dmap.ENV[env_name].gym_id, sigma=0.0), gym.make(dmap.ENV[env_name].stock_id)
    acts = np.random.default_rng(1).uniform(-1, 1, (1000, ours.action_space.shape[0])).astype(np.float32)
    o1, info = ours.reset(seed=7)
    o2, _ = stock.reset(seed=7)
    assert np.all(info["morphology"] == 0)
    for a in acts:
        np.testing.assert_allclose(o1, o2, atol=1e-6)
        o1, r1, t1, tr1, _ = ours.step(a)
        o2, r2, t2, tr2, _ = stock.step(a)
        assert abs(r1 - r2) <= 1e-6 and (t1, tr1) == (t2, tr2)
        if t1 or tr1:
            o1, _ = ours.reset()
            o2, _ = stock.reset()


@pytest.mark.parametrize("env_name", ENVS)
def test_the_batched_robot_steps_as_the_stock_robot_does_bit_for_bit(env_name):
    """MorphRobot's calc_state and apply_action (one PyBullet call per step where the stock robot
    makes one per joint and per part) and MorphEnv's reset without the stock snapshot, against the
    stock WalkerBase methods and the stock env reset (its snapshot saved, then dropped) on the same
    perturbed bodies: 600 steps of actions beyond [-1, 1], falls, resets and a switch of body
    mid-episode give the same observations, rewards, ends and distances, bit for bit."""
    from pybullet_envs_gymnasium.gym_locomotion_envs import WalkerBaseBulletEnv
    from pybullet_envs_gymnasium.robot_locomotors import WalkerBase

    def stock_reset(env, seed, options):
        env.stateId = -1   # else it would restore the previous body
        out = WalkerBaseBulletEnv.reset(env, seed=seed, options=options)
        env._p.removeState(env.stateId)
        return out
    cls = dmap.ENV_CLASSES[env_name]
    stock_robot = type("StockRobot", (cls.robot_class,), {"calc_state": WalkerBase.calc_state,
                                                          "apply_action": WalkerBase.apply_action})
    stock = type("Stock", (cls,), {"robot_class": stock_robot, "_reset_scene": stock_reset})
    runs = []
    for env in (cls(sigma=0.3), stock(sigma=0.3)):
        rng, seen = np.random.default_rng(3), [env.reset(seed=3)[0]]
        for t, a in enumerate(rng.uniform(-1.5, 1.5, (600, env.action_space.shape[0])).astype(np.float32)):
            obs, reward, terminated, _, info = env.step(a)
            seen.append(np.concatenate([obs, [reward, terminated, info["distance"]]]))
            if terminated or t % 200 == 199:
                seen.append(env.reset()[0])
            if t == 100:
                seen.append(env.set_morphology(rng.uniform(-0.3, 0.3, len(dmap.ENV[env_name].names))))
        runs.append(np.concatenate(seen))
        env.close()
    np.testing.assert_array_equal(*runs)


def _shapes(client, body):
    """{link name: [(length, radius) of each visual shape]} and {link name: link frame position}."""
    names = {-1: client.getBodyInfo(body)[0].decode()}
    names.update({j: client.getJointInfo(body, j)[12].decode() for j in range(client.getNumJoints(body))})
    shapes = {}
    for v in client.getVisualShapeData(body):
        dims = (v[3][0], v[3][0]) if v[2] == 2 else (v[3][0], v[3][1])  # sphere: (radius, radius)
        shapes.setdefault(names[v[1]], []).append(dims)
    frames = {names[j]: np.array(client.getLinkState(body, j)[4]) for j in range(client.getNumJoints(body))}
    return shapes, frames


def _loaded(env_name, p):
    env = gym.make(dmap.ENV[env_name].gym_id).unwrapped
    env.reset(seed=0, options={"morphology": p})
    # joint noise would move the frames: read the geometry at zero joint angles
    for j in env.ordered_joints:
        j.reset_current_position(0.0, 0.0)
    return env, _shapes(env._p, env.robot.objects[0])


@pytest.mark.parametrize("env_name", ENVS)
def test_loaded_body_has_the_perturbed_geometry(env_name):
    """Radii and segment lengths read back from PyBullet equal stock x (1+p), group by group.

    getCollisionShapeData crashes PyBullet 3.2.7 on MJCF capsules, so the shapes are read from
    getVisualShapeData (built from the same geoms) and the segment ends from link frames.
    """
    n = len(dmap.ENV[env_name].names)
    p = np.linspace(-0.45, 0.45, n)[np.random.default_rng(3).permutation(n)]
    _, (stock_shapes, stock_frames) = _loaded(env_name, np.zeros(n))
    _, (shapes, frames) = _loaded(env_name, p)
    root = dmap._stock_tree(env_name).getroot()
    body_of = {g.get("name"): (b.get("name"), list(b.findall("geom")).index(g))
               for b in root.iter("body") for g in b.findall("geom")}
    for (name, kind, geoms), value in zip(dmap.ENV[env_name].morphology, p):
        for geom in geoms:
            body, k = body_of[geom]
            link = body if body in shapes else next(iter(shapes))  # the root body is the base
            length, radius = shapes[link][k]
            stock_length, stock_radius = stock_shapes[link][k]
            if kind == "thickness":
                assert radius == pytest.approx(stock_radius * (1 + value), rel=1e-5), (name, geom)
            elif root.find(f".//geom[@name='{geom}']").get("type") != "sphere":
                assert length == pytest.approx(stock_length * (1 + value), rel=1e-5), (name, geom)
    # child joints sit at the moved segment ends: pivot distances scale with the segment
    chains = {"hopper": [("link0_6", "link0_8", "leg_length"), ("link0_8", "link0_10", "leg_length")],
              "walker": [("link0_6", "link0_8", "leg_length"), ("link0_12", "link0_14", "leg_length")],
              "ant": [("link0_3", "link0_5", "front_left_leg_length"),
                      ("link0_18", "link0_20", "back_right_leg_length")],
              "half_cheetah": [("link0_6", "link0_12", "torso_length")]}[env_name]
    for a, b, name in chains:
        value = p[dmap.ENV[env_name].names.index(name)]
        d, d0 = np.linalg.norm(frames[a] - frames[b]), np.linalg.norm(stock_frames[a] - stock_frames[b])
        assert d == pytest.approx(d0 * (1 + value), rel=1e-5), (a, b, name)


@pytest.mark.parametrize("env_name", ["hopper", "walker"])
def test_body_starts_standing_on_the_floor(env_name):
    """The lift keeps the lowest point at the stock height: longer legs raise the torso."""
    n = len(dmap.ENV[env_name].names)
    longer, shorter = np.zeros(n), np.zeros(n)
    longer[3], shorter[3] = 0.4, -0.4
    (_, lift_up), (_, lift_down) = dmap.perturbed_mjcf(env_name, longer), dmap.perturbed_mjcf(env_name, shorter)
    assert lift_up == pytest.approx(0.4 * 0.95) and lift_down == pytest.approx(-0.4 * 0.95)
    env = gym.make(dmap.ENV[env_name].gym_id).unwrapped
    env.reset(seed=0, options={"morphology": longer})
    assert env.robot.initial_z == pytest.approx(1.25 + 0.38, abs=1e-6)


@pytest.mark.parametrize("env_name", ENVS)
def test_sampling_range_variety_and_seeding(env_name):
    for sigma in (0.1, 0.5):
        env = gym.make(dmap.ENV[env_name].gym_id, sigma=sigma)
        ps = [env.reset(seed=5 if i == 0 else None)[1]["morphology"] for i in range(8)]
        ps = np.array(ps)
        assert np.all(np.abs(ps) <= sigma) and len({tuple(p) for p in ps}) == len(ps)
        if env_name == "half_cheetah" and sigma >= 0.5:
            limbs = [dmap.ENV[env_name].names.index(n) for n in dmap.ENV[env_name].floor[0]]
            assert ps[:, limbs].min() >= -0.3
        again = gym.make(dmap.ENV[env_name].gym_id, sigma=sigma)
        qs = [again.reset(seed=5 if i == 0 else None)[1]["morphology"] for i in range(8)]
        np.testing.assert_array_equal(ps, np.array(qs))


def test_cheetah_clip_only_from_sigma_05():
    rng = np.random.default_rng(0)
    low = dmap.sample_morphology("half_cheetah", 0.3, rng, n=2000)
    high = dmap.sample_morphology("half_cheetah", 0.7, rng, n=2000)
    limbs = [dmap.ENV["half_cheetah"].names.index(n) for n in dmap.ENV["half_cheetah"].floor[0]]
    others = [i for i in range(7) if i not in limbs]
    assert low.min() < -0.29 and high[:, limbs].min() == -0.3 and high[:, others].min() < -0.6


def test_bad_input_is_one_clear_error():
    with pytest.raises(dmap.DmapError, match="unknown env 'mouse'"):
        dmap.make_env("mouse")
    for sigma in (1.0, -0.1, 2):
        with pytest.raises(ValueError, match=r"sigma must lie in \[0, 1\)"):
            gym.make(dmap.ENV["hopper"].gym_id, sigma=sigma)
    env = gym.make(dmap.ENV["hopper"].gym_id)
    with pytest.raises(ValueError, match="needs 5 values"):
        env.reset(options={"morphology": [0.1, 0.2]})
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        env.reset(options={"morphology": [0, 0, 0, 1.5, 0]})
    with pytest.raises(ValueError, match="thickness must stay > -1"):
        env.reset(options={"morphology": [-1, 0, 0, 0, 0]})
    with pytest.raises(ValueError, match="finite"):
        env.unwrapped.set_morphology([0, np.nan, 0, 0, 0])


def test_gait_fields_a_body_at_rest_has_speed_zero_and_a_pushed_body_moves():
    env = dmap.make_env("hopper", 0.3)
    env.reset(seed=0)
    for _ in range(30):
        info = env.step(np.zeros(3, np.float32))[4]
    assert abs(info["distance"]) < 0.05 and abs(info["speed"]) < 0.1
    u = env.unwrapped
    u._p.resetBaseVelocity(u.robot.objects[0], [2.0, 0, 0], [0, 0, 0])
    before = info["distance"]
    info = env.step(np.zeros(3, np.float32))[4]
    assert info["distance"] - before > 0.01 and info["speed"] == pytest.approx(info["distance"] / (31 * 0.0165))
    env.close()


def test_amputated_limb_is_still_a_valid_body():
    env = gym.make(dmap.ENV["ant"].gym_id)
    p = np.zeros(9)
    p[5] = -1.0  # front left leg at a 1 % stub
    env.reset(seed=0, options={"morphology": p})
    for _ in range(50):
        obs, reward, *_ = env.step(env.action_space.sample())
    assert np.all(np.isfinite(obs)) and np.isfinite(reward)


@pytest.mark.parametrize("env_name", ENVS)
def test_set_morphology_switches_mid_episode(env_name):
    env = gym.make(dmap.ENV[env_name].gym_id, sigma=0.1)
    env.reset(seed=2)
    for _ in range(20):
        env.step(np.full(env.action_space.shape, 0.1, np.float32))
    u = env.unwrapped
    angles = [j.get_position() for j in u.ordered_joints]
    p2 = np.full(len(dmap.ENV[env_name].names), 0.25)
    contacts, clearance = u.robot.feet_contact.copy(), u.ground_clearance()
    u.set_morphology(p2)
    np.testing.assert_allclose([j.get_position() for j in u.ordered_joints], angles, atol=1e-9)
    assert u.ground_clearance() == pytest.approx(clearance, abs=1e-6)   # longer limbs: lifted, not in the floor
    np.testing.assert_array_equal(u.robot.feet_contact, contacts)   # the stock reset would zero them
    shapes, _ = _shapes(u._p, u.robot.objects[0])
    _, (expect, _) = _loaded(env_name, p2)
    assert shapes == expect
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert np.all(np.isfinite(obs)) and np.isfinite(reward) and not terminated
    np.testing.assert_array_equal(info["morphology"], p2)


def test_a_switched_body_with_longer_legs_is_not_thrown_out_of_the_floor():
    """Ant test body 0 -> 1 at σ 0.3: kept at the old base height, the new legs would start 0.2 m
    inside the floor and PyBullet would throw the body at ~2.7 m/s; lifted, it stays near rest."""
    bodies = dmap.load_testset("ant", 0.3)[0]
    env = gym.make(dmap.ENV["ant"].gym_id, sigma=0.3)
    env.reset(seed=0, options={"morphology": bodies[0]})
    rng, u = np.random.default_rng(0), env.unwrapped
    for _ in range(200):
        env.step(rng.uniform(-1, 1, 8).astype(np.float32))
    u.set_morphology(bodies[1])
    xy = [dmap.com_xy(env)]
    for _ in range(30):
        env.step(np.zeros(8, np.float32))
        xy.append(dmap.com_xy(env))
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / u.scene.dt
    assert speed.mean() < 0.3, speed.mean()
    env.close()


def test_a_switched_body_is_seen_at_once_and_weighed_anew():
    """After a mid-episode switch the policy's s_t is the new body's (H(t) keeps the old pairs),
    and the centre of mass uses the new body's link masses (PyBullet reuses the body id)."""
    env = dmap.make_env("hopper")
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.zeros(env.action_space.shape, np.float32))
    u = env.unwrapped
    dmap.com_xy(env)
    old_masses = u.link_masses().copy()
    history = env._obs()["history"]
    obs = env.set_morphology(np.full(len(dmap.ENV["hopper"].names), 0.4))
    np.testing.assert_array_equal(obs["state"], u.robot.calc_state().astype(np.float32))
    np.testing.assert_array_equal(obs["history"], history)
    dmap.com_xy(env)
    masses = [u._p.getDynamicsInfo(u.robot.objects[0], j)[0] for j in range(-1, u._p.getNumJoints(u.robot.objects[0]))]
    np.testing.assert_allclose(u.link_masses(), masses)
    assert not np.allclose(u.link_masses(), old_masses)    # thicker, longer limbs weigh more
    env.reset(seed=1)                                      # a reset reloads a body under that id too
    assert u._masses is None
    env.close()


def test_no_temp_files_left_behind(monkeypatch):
    """Every body's temp MJCF is removed once loaded (counted by this process's own files: other
    processes on the machine build bodies in /dev/shm too)."""
    made, real = [], dmap.tempfile.mkstemp

    def recording(*args, **kw):
        fd, path = real(*args, **kw)
        made.append(path)
        return fd, path
    monkeypatch.setattr(dmap.tempfile, "mkstemp", recording)
    env = gym.make(dmap.ENV["walker"].gym_id, sigma=0.5)
    for i in range(5):
        env.reset(seed=i)
    env.unwrapped.set_morphology(np.zeros(5))
    assert len(made) >= 6 and not any(os.path.exists(path) for path in made)


def _build_and_read(args):
    env_name, value = args
    p = np.full(len(dmap.ENV[env_name].names), value)
    radii = []
    env = gym.make(dmap.ENV[env_name].gym_id).unwrapped
    for _ in range(15):
        env.reset(options={"morphology": p})
        radii.append(sorted(r for shapes in _shapes(env._p, env.robot.objects[0])[0].values()
                            for _, r in shapes))
    return radii


def test_two_processes_building_bodies_do_not_interfere():
    with mp.get_context("spawn").Pool(2) as pool:
        a, b = pool.map(_build_and_read, [("hopper", 0.3), ("hopper", -0.3)])
    assert all(r == a[0] for r in a) and all(r == b[0] for r in b)
    assert a[0] == pytest.approx([x * 1.3 for x in sorted([0.05, 0.05, 0.04, 0.06])], rel=1e-5)
    assert b[0] == pytest.approx([x * 0.7 for x in sorted([0.05, 0.05, 0.04, 0.06])], rel=1e-5)


# --- Test sets ---------------------------------------------------------------------------------

def test_committed_testsets_are_the_generated_ones():
    for env_name in ENVS:
        for sigma in dmap.SIGMAS_TEST:
            assert dmap.testset_path(env_name, sigma).read_text() == dmap.make_testset(env_name, sigma)
            bodies, checksum = dmap.load_testset(env_name, sigma)
            assert bodies.shape == (100, len(dmap.ENV[env_name].names))
            assert np.abs(bodies).max() <= sigma and len(checksum) == 64


def test_testset_seed_stream_is_not_a_training_stream():
    """No training seed 0..999 reproduces a test body (the streams are disjoint)."""
    bodies, _ = dmap.load_testset("hopper", 0.1)
    first = set(np.round(bodies[:, 0], 6))
    for seed in range(1000):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(dmap.MORPH_STREAM,)))
        assert round(float(dmap.sample_morphology("hopper", 0.1, rng)[0]), 6) not in first


def body_geometry(xml_text):
    """{link: (centre of mass relative to the torso's, mass, sorted shape sizes)} of a body's links
    with mass, as PyBullet loads it: what two constructions of one body must share. (Shapes are
    read from the visual data, which the MJCF importer builds from the same geoms:
    getCollisionShapeData crashes on these links in pybullet 3.2.7.)"""
    import pybullet as pb
    client = pb.connect(pb.DIRECT)
    try:
        with dmap._mjcf_file(xml_text) as path:
            ids = pb.loadMJCF(path, physicsClientId=client)
        links = {}
        for body in ids:
            shapes = pb.getVisualShapeData(body, physicsClientId=client)
            parts = [(-1, pb.getBodyInfo(body, physicsClientId=client)[0].decode(),
                      pb.getBasePositionAndOrientation(body, physicsClientId=client)[0])]
            parts += [(j, pb.getJointInfo(body, j, physicsClientId=client)[12].decode(),
                       pb.getLinkState(body, j, physicsClientId=client)[0])
                      for j in range(pb.getNumJoints(body, physicsClientId=client))]
            for j, name, com in parts:
                mass = pb.getDynamicsInfo(body, j, physicsClientId=client)[0]
                if mass > 0:   # the massless joint links of the importer carry no geometry
                    links[name] = (np.array(com), mass, sorted(tuple(np.round(v[3], 6)) for v in shapes if v[1] == j))
    finally:
        pb.disconnect(client)
    torso = links["torso"][0]
    return {name: (com - torso, mass, dims) for name, (com, mass, dims) in links.items()}


@pytest.mark.parametrize("env_name", ENVS)
def test_the_authors_bodies_are_ours_built_from_their_recovered_p(env_name):
    """A body of the authors' release (committed: artifacts/paper/mjcf) gives back its p, and our
    construction from that p has their masses, shapes and, but for HalfCheetah, link positions
    (relative to the torso; the start height differs, see the README)."""
    xml = (dmap.ROOT / "artifacts" / "paper" / "mjcf" / f"{env_name}_sigma0.7_0.xml").read_text()
    p, spread = dmap.authors_body(env_name, xml)
    body = dmap.load_testset(env_name, 0.7, "paper")[0][0]
    np.testing.assert_allclose(p, body, atol=5e-7)
    assert spread < 1e-12 and np.abs(body).max() <= 0.7
    theirs, ours = body_geometry(xml), body_geometry(dmap.perturbed_mjcf(env_name, body)[0])
    assert set(theirs) == set(ours)
    for link, (com, mass, shapes) in theirs.items():
        assert mass == pytest.approx(ours[link][1], rel=1e-5)
        np.testing.assert_allclose(np.array(shapes), np.array(ours[link][2]), atol=2e-6)
    moved = max(np.abs(com - ours[link][0]).max() for link, (com, _, _) in theirs.items())
    if env_name == "half_cheetah":   # their torso grows forwards only, their limbs move along `pos`
        assert 0.005 < moved < 0.02
    else:
        assert moved < 1e-5


def test_the_released_returns_reproduce_the_papers_printed_tables(tmp_path, monkeypatch):
    returns, printed = dmap.paper_returns(), dmap.paper_results()
    assert len(printed) == 288
    for (env_name, train, test, arch), (mean, sem) in printed.items():
        ours = dmap.mean_sem(returns[env_name, arch, train, test])
        assert abs(ours[0] - mean) <= 0.5 + 1e-9 and abs(ours[1] - sem) <= 0.5 + 1e-9
    assert sorted(returns["ant", "oracle", 0.5, 0.5]) == [0, 1, 3, 4, 5]     # the release has no seed 2 there
    edited = tmp_path / "returns.json"
    edited.write_text(dmap.PAPER_RETURNS.read_text().replace("1", "2", 1))
    monkeypatch.setattr(dmap, "PAPER_RETURNS", edited)
    dmap.paper_returns.cache_clear()
    try:
        with pytest.raises(dmap.DmapError, match="fails its checksum"):
            dmap.paper_returns()
    finally:
        dmap.paper_returns.cache_clear()


def test_an_eval_on_the_papers_bodies_is_its_own_file_and_compares_body_by_body(tmp_path):
    cell = dmap.Cell("hopper", "simple", 0.3, 0)
    dmap.train(dmap.TrainConfig.for_cell(cell, "smoke"), tmp_path, progress=False, log=lambda *_: None)
    ours, = dmap.evaluate_cell(tmp_path, cell, [0.3], n_bodies=2, log=lambda *_: None)
    before = ours.read_bytes()
    paper, = dmap.evaluate_cell(tmp_path, cell, [0.3], n_bodies=2, log=lambda *_: None, testset="paper")
    assert paper.name == "eval_sigma0.3_bodies2_paper.json" and ours.read_bytes() == before
    assert json.loads(paper.read_text())["testset"] == "paper"
    artifacts = dmap.Artifacts(tmp_path)
    got = {t: artifacts.results(cell.point, [0], 0.3, 2, testset=t)[0] for t in dmap.TESTSETS}
    assert not np.array_equal(got["ours"], got["paper"])                 # other bodies, other returns
    table = dmap.build_table("tab:ood_sigma_03", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0], "smoke", 2, True, "paper")
    c = table["rows"][1][-1][0]                                          # Hopper σ=0.3, Simple
    theirs = np.mean(list(dmap.paper_returns()["hopper", "simple", 0.3, 0.3].values()), axis=0)[:2]
    assert c["vs_paper"][0] == pytest.approx(np.mean(got["paper"] - theirs))
    assert "ours − paper" in dmap.cell_text(c) and "the paper's own" in table["caption"]
    problems, files = dmap.verify_integrity(tmp_path)
    assert not problems


def test_testset_missing_or_edited_is_refused(tmp_path, monkeypatch):
    shutil.copytree(dmap.TESTSET_DIR, tmp_path / "testsets")
    monkeypatch.setattr(dmap, "TESTSET_DIR", tmp_path / "testsets")
    monkeypatch.setattr(dmap, "ROOT", tmp_path)
    path = dmap.testset_path("hopper", 0.3)
    text = path.read_text()
    first = json.loads(text)["bodies"][0][0]
    path.write_text(text.replace(json.dumps(first), json.dumps(round(first + 0.01, 6)), 1))
    with pytest.raises(dmap.DmapError, match="edited or is corrupt"):
        dmap.load_testset("hopper", 0.3)
    path.write_text(text[:200])
    with pytest.raises(dmap.DmapError, match="edited or is corrupt"):
        dmap.load_testset("hopper", 0.3)
    path.unlink()
    with pytest.raises(dmap.DmapError, match="is missing"):
        dmap.load_testset("hopper", 0.3)
    assert dmap.write_testsets() == [path] and path.read_text() == text   # only the missing one, the same bodies
    with pytest.raises(dmap.DmapError, match="pass --force"):
        dmap.write_testsets()
    dmap.write_testsets(force=True)
    assert path.read_text() == text


# ---------------------------------------------------------------------------------------------
# 3. The history H(t)
# ---------------------------------------------------------------------------------------------

def test_history_is_zero_padded_and_oldest_first():
    env = dmap.make_env("hopper", sigma=0.1)
    obs, _ = env.reset(seed=0)
    assert obs["history"].shape == (15 + 3, dmap.T)
    assert not obs["history"].any() and not obs["prev_action"].any()
    states, actions = [obs["state"]], []
    for t in range(40):
        a = np.full(3, (t % 7) / 7 - 0.5, np.float32)
        obs, *_ = env.step(a)
        actions.append(a)
        states.append(obs["state"])
        k = min(t + 1, dmap.T)      # pairs available so far
        h = obs["history"]
        assert not h[:, :dmap.T - k].any()
        np.testing.assert_array_equal(h[:15, dmap.T - k:], np.array(states[t + 1 - k:t + 1]).T)
        np.testing.assert_array_equal(h[15:, dmap.T - k:], np.array(actions[t + 1 - k:t + 1]).T)
        np.testing.assert_array_equal(obs["prev_action"], a)


# ---------------------------------------------------------------------------------------------
# 4. Replay and env workers
# ---------------------------------------------------------------------------------------------

def test_replay_history_equals_the_online_history():
    """At episode starts, mid-episode and across the ring's wrap-around."""
    replay = dmap.Replay("hopper", 2, 2 * 150, prioritized=True)
    rollout = dmap.Rollout("hopper", 0.3, 2, seed=3)
    rng, online = np.random.default_rng(0), []
    try:
        for _ in range(500):
            online.append({k: v.copy() for k, v in rollout.obs.items()})
            rollout.step(rng.uniform(-0.05, 0.05, (2, 3)).astype(np.float32), replay)
    finally:
        rollout.close()
    n, cap = replay.n, replay.cap
    logical = np.arange(n - cap + dmap.T, n)
    seen = {"start": 0, "long": 0, "wrapped": 0}
    for e in range(2):
        slots = torch.as_tensor(e * cap + logical % cap)
        batch = replay.gather(slots)
        for i, j in enumerate(logical):
            k = int(replay.data["k"][e, j % cap])
            for key in ("state", "prev_action", "history"):
                np.testing.assert_array_equal(batch["obs"][key][i].numpy(), online[j][key][e])
            if j + 1 < n and int(replay.data["k"][e, (j + 1) % cap]) == k + 1:   # same episode
                for key in ("state", "prev_action", "history"):
                    np.testing.assert_array_equal(batch["next_obs"][key][i].numpy(), online[j + 1][key][e])
            seen["start"] += k == 0
            seen["long"] += k >= dmap.T
            seen["wrapped"] += j % cap < dmap.T <= k
    assert n > 2 * cap and all(v > 0 for v in seen.values()), seen


def test_prioritised_sampling_follows_priorities():
    replay = dmap.Replay("hopper", 1, 200, prioritized=True, per_weights="batch")
    for i in range(300):   # wraps: the T slots before the oldest are retired (priority 0)
        replay.add(np.zeros((1, 15)), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 15)), np.zeros(1),
                   np.zeros((1, 5)), np.array([i]))
    live = np.arange(300 - 200 + dmap.T, 300) % 200
    replay.sample(1)   # new priorities reach the tree at the next sample
    assert torch.equal(replay.tree.leaves(torch.arange(200)) > 0, torch.isin(torch.arange(200), torch.as_tensor(live)))
    replay.update_priorities(torch.as_tensor(live[:2]), torch.tensor([9.0, 0.0]))
    torch.manual_seed(0)
    slots, _, w = replay.sample(20000)
    assert set(slots.tolist()) <= set(live.tolist())
    p = (np.array([9.0, 0.0]) + dmap.PER_EPS) ** dmap.PER_ALPHA
    total = p.sum() + (len(live) - 2) * 1.0
    share = (slots == int(live[0])).float().mean().item()
    assert abs(share - p[0] / total) < 0.01 and w.max() == 1.0 and w.min() > 0


def test_importance_weights_are_normalised_by_the_buffer_wide_largest():
    """RLlib: w_i = (N P(i))^-beta / (N P_min)^-beta, P_min from the smallest stored priority."""
    replay = dmap.Replay("hopper", 1, 200, prioritized=True)
    for i in range(100):
        replay.add(np.zeros((1, 15)), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 15)), np.zeros(1),
                   np.zeros((1, 5)), np.array([i]))
    replay.sample(1)
    priority = np.linspace(0.5, 4.0, 100)
    replay.update_priorities(torch.arange(100), torch.as_tensor(priority))
    slots, _, w = replay.sample(64)
    p = (priority + dmap.PER_EPS) ** dmap.PER_ALPHA
    expected = (p[slots.numpy()] / p.min()) ** -dmap.PER_BETA
    np.testing.assert_allclose(w.numpy(), expected, rtol=1e-6)
    assert w.max() < 1.0 or slots.eq(0).any()


@pytest.mark.parametrize("n", [1, 64, 65, 4097, 300_000])
def test_sum_tree_find_is_the_cumsum_search(n):
    """The 64-ary tree picks what a search of the flat cumulative sum picks, a draw at the very
    top of the total (a rounding edge) still lands on the last nonzero leaf, and the min tree
    follows the smallest positive leaf as slots are retired and written."""
    g = torch.Generator().manual_seed(n)
    p = torch.rand(n, dtype=torch.float64, generator=g) * (torch.rand(n, generator=g) > 0.3)
    p[0] = 0.5
    tree = dmap.SumTree(n, "cpu")
    tree.set(torch.arange(n), p)
    assert torch.isclose(tree.total(), p.sum())
    u = torch.rand(5000, dtype=torch.float64, generator=g) * tree.total()
    assert torch.equal(tree.find(u), torch.searchsorted(p.cumsum(0), u, right=True))
    assert tree.find(tree.total()[None]).item() == p.nonzero()[-1].item()
    assert tree.min_positive() == p[p > 0].min()
    smallest = torch.where(p > 0, p, torch.inf).argmin(keepdim=True)
    tree.set(smallest, torch.zeros(1, dtype=torch.float64))                      # retire it
    tree.set(torch.tensor([n - 1]), torch.tensor([0.25], dtype=torch.float64))
    q = tree.leaves(torch.arange(n))
    assert tree.min_positive() == q[q > 0].min()
    restored = dmap.SumTree(n, "cpu")
    restored.load_state_dict(tree.state_dict())
    assert torch.equal(restored.tree, tree.tree)


def test_a_sum_tree_write_with_repeated_slots_keeps_each_slots_last_value():
    """A batch sampled with replacement repeats slots: the CPU's serial write keeps the last value,
    an unordered (CUDA) one any; the tree keeps the last, so every device agrees."""
    tree = dmap.SumTree(130, "cpu")
    tree.set(torch.tensor([3, 70, 3, 129, 70, 3]), torch.tensor([1.0, 2.0, 4.0, 8.0, 16.0, 32.0], dtype=torch.float64))
    leaves = tree.leaves(torch.arange(130))
    assert leaves[3] == 32.0 and leaves[70] == 16.0 and leaves[129] == 8.0 and leaves.sum() == 56.0
    assert tree.total() == 56.0 and tree.min_positive() == 8.0


def test_replay_stores_each_transition_once():
    replay = dmap.Replay("ant", 2, 20_000, prioritized=False)
    n_s, n_a, n_p = dmap.ENV["ant"].dims
    raw = (2 * n_s + n_a + 2 + n_p) * 4  # s, s', a, r, done, p as float32
    assert replay.nbytes() / 20_000 <= 2 * raw


# ---------------------------------------------------------------------------------------------
# 5. Networks and 6. SAC
# ---------------------------------------------------------------------------------------------


def lin(a, b):
    return a * b + b


def expected_params(env_name):
    """Parameter counts from the layer sizes of the paper's table (hand-written, not read from code)."""
    n_s, n_a, n_p = dmap.ENV[env_name].dims
    conv32 = lin(3 * 32, 32) * 2                       # conv layers 2 and 3, 32 -> 32 filters, k=3
    tcn_encoder = lin(n_s + n_a, 128) + lin(128, 32) + lin(5 * 32, 32) + conv32 + lin(3 * 32, 4)
    oracle_encoder = lin(n_p, 256) + lin(256, 128) + lin(128, 4)
    policy128 = lin(n_s + n_a + 4, 128) + lin(128, 128) + lin(128, 2 * n_a)
    oracle_critic = 2 * (oracle_encoder + lin(n_s + n_a + 4 + n_a, 128) + lin(128, 128) + lin(128, 1))
    dmap_actor = (lin(5 * 1, 32) + conv32 + lin(96, 128) + lin(128, 32) + lin(32, n_a) + lin(32, 4)
                  + n_a * ((n_s + n_a + 4) * 32 + 32 + 32 * 32 + 32 + 32 * 2 + 2))
    return {"simple": (lin(n_s, 256) + lin(256, 256) + lin(256, 2 * n_a),
                       2 * (lin(n_s + n_a, 256) + lin(256, 256) + lin(256, 1))),
            "oracle": (oracle_encoder + policy128, oracle_critic),
            "tcn": (tcn_encoder + policy128, oracle_critic),
            "rma": (oracle_encoder + policy128 + tcn_encoder, oracle_critic),
            "dmap": (dmap_actor, oracle_critic)}


@pytest.mark.parametrize("env_name", ENVS)
def test_parameter_counts_match_the_paper_sizes(env_name):
    for arch, (actor_count, critic_count) in expected_params(env_name).items():
        actor, critic = dmap.build_nets(arch, env_name)
        assert (dmap.n_params(actor), dmap.n_params(critic)) == (actor_count, critic_count), arch
    out = run_cli("describe", "--env", env_name)
    assert out.returncode == 0
    for arch, (actor_count, critic_count) in expected_params(env_name).items():
        assert f"{arch:7s} actor {actor_count:7d} params" in out.stdout
        assert f"twin critic {critic_count:7d} params" in out.stdout


def obs_batch(env_name, b=6, seed=0):
    return dmap.random_batch(env_name, b, generator=torch.Generator().manual_seed(seed))["obs"]


def test_dmap_attention_is_over_channels():
    torch.manual_seed(0)
    actor, _ = dmap.build_nets("dmap", "ant")
    obs = obs_batch("ant")
    K, E = actor.attention(obs["history"])
    assert K.shape == (6, 36, 8) and E.shape == (6, 8, dmap.N_V)
    torch.testing.assert_close(K.sum(1), torch.ones(6, 8))
    perm = torch.randperm(36)
    K2, E2 = actor.attention(obs["history"][:, perm])
    torch.testing.assert_close(K2, K[:, perm])
    torch.testing.assert_close(E2, E, atol=1e-5, rtol=1e-5)


def authors_released_attention(f, key, value, b, c, n_a, n_v):
    """The authors' get_keys_and_values + matmul, as loops: their flat (B*C, .) outputs are
    reshaped to (B, N_A, C) and (B, N_V, C) in memory order, softmax over the last axis."""
    flat_k, flat_v = key(f), value(f)                                   # (B*C, N_A), (B*C, N_V)
    E = torch.zeros(b, n_a, n_v)
    for i in range(b):
        k_rows = flat_k[i * c:(i + 1) * c].reshape(-1)                  # memory order of the block
        v_rows = flat_v[i * c:(i + 1) * c].reshape(-1)
        keys = torch.stack([torch.stack([k_rows[j * c + ch] for ch in range(c)]) for j in range(n_a)])
        vals = torch.stack([torch.stack([v_rows[m * c + ch] for ch in range(c)]) for m in range(n_v)])
        keys = torch.softmax(keys, dim=1)
        for j in range(n_a):
            for m in range(n_v):
                E[i, j, m] = sum(keys[j, ch] * vals[m, ch] for ch in range(c))
    return E


def test_released_attention_is_the_authors_computation():
    torch.manual_seed(0)
    actor = dmap.DMAPActor(*dmap.ENV["hopper"].dims, attention="released")
    obs = obs_batch("hopper", b=2)
    K, E = actor.attention(obs["history"])
    b, c, t = obs["history"].shape
    f = actor.features(actor.conv(obs["history"].reshape(b * c, 1, t)))
    expected = authors_released_attention(f, actor.key, actor.value, b, c, 3, dmap.N_V)
    torch.testing.assert_close(E, expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(K.sum(1), torch.ones(b, 3))             # still sums to 1 per joint
    formula = dmap.DMAPActor(*dmap.ENV["hopper"].dims)
    formula.load_state_dict(actor.state_dict())                         # same weights, other K
    assert not torch.allclose(formula.attention(obs["history"])[1], E)


@pytest.mark.parametrize("c_in", [1, dmap.CONV_FILTERS])        # DMAP's one-channel rows, TCN's 32 channels
def test_banded_gemms_equal_conv1d_in_fp32_forward_and_gradients(c_in):
    torch.manual_seed(0)
    conv = dmap.TemporalConv(c_in)
    x = torch.randn(64, c_in, dmap.T, requires_grad=True)
    outs, grads = [], []
    for fn in (conv, lambda x: conv(x, banded=True)):
        conv.zero_grad()
        x.grad = None
        y = fn(x)
        (y * torch.linspace(-1, 1, y.shape[1])).sum().backward()
        outs.append(y.detach())
        grads.append([x.grad.clone()] + [p.grad.clone() for p in conv.parameters()])
    torch.testing.assert_close(outs[1], outs[0], atol=1e-6, rtol=1e-6)
    for a, b in zip(*grads):   # a gradient sums ~1800 products in another order: fp32 rounding is
        # relative to the tensor's scale, not to each (possibly tiny) element (2 of 5120 missed 1e-6)
        torch.testing.assert_close(b, a, atol=1e-5 * a.abs().max().item(), rtol=1e-6)
    assert not any(k.startswith("band") for k in conv.state_dict())   # checkpoints hold the Conv1d weights


def test_fused_linear_relu_has_autograds_values_and_gradients():
    torch.manual_seed(0)
    x = torch.randn(300, 24, requires_grad=True)
    w, b = torch.randn(40, 24, requires_grad=True), torch.randn(40, requires_grad=True)
    probe = torch.randn(300, 40)
    results = []
    for fn in (lambda: F.relu(F.linear(x, w, b)), lambda: dmap.linear_relu(x, w, b)):
        for t in (x, w, b):
            t.grad = None
        y = fn()
        (y * probe).sum().backward()
        results.append([y.detach()] + [t.grad.clone() for t in (x, w, b)])
    for expected, got in zip(*results):
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    y = dmap.relu_mlp(dmap.mlp([24, 16, 8], nn.ReLU()), x, bf16=True)   # bf16 out, fp32 grads
    y.float().sum().backward()
    assert y.dtype == torch.bfloat16 and (y >= 0).all() and w.grad.dtype == torch.float32


@pytest.mark.parametrize("arch", dmap.ENCODER_ARCHS)
def test_the_bf16_encoder_is_within_one_percent_of_fp32(arch):
    torch.manual_seed(0)
    fp32, _ = dmap.build_nets(arch, "hopper")
    bf16, _ = dmap.build_nets(arch, "hopper", precision="bf16")
    bf16.load_state_dict(fp32.state_dict())
    obs = obs_batch("hopper", b=64)
    with torch.no_grad():
        a, b = fp32(obs)[0], bf16(obs)[0]
    assert b.dtype == torch.float32 and 0 < (b - a).norm() / a.norm() < 0.01
    small = obs_batch("hopper", b=2)                      # acting's few samples run fp32
    with torch.no_grad():
        torch.testing.assert_close(bf16(small)[0], fp32(small)[0], atol=0, rtol=0)
    mean, _, _ = bf16(obs)
    mean.sum().backward()                                # fp32 master weights get fp32 gradients
    assert all(p.grad.dtype == torch.float32 for p in bf16.parameters() if p.grad is not None)


def test_huber_loss_and_priorities_are_rllibs():
    """Hand-computed: twin TDs (0.5, -3) and (2, 0.25) -> Huber 0.125, 2.5 | 1.5, 0.03125."""
    sac = dmap.SAC("simple", "hopper", dmap.sac_hparams())
    q = torch.tensor([[1.5, 2.0], [-2.0, 1.25]])                       # (twin, B)
    target = torch.tensor([1.0, 0.0]) + torch.tensor([0.0, 1.0])        # q - target: [[0.5, 1], [-3, 0.25]]
    class Fixed(torch.nn.Module):
        inputs = ("state",)

        def __init__(self, out):
            super().__init__()
            self.out = out

        def forward(self, obs, action):
            return self.out
    sac.critic, sac.critic_target = Fixed(q), Fixed(torch.zeros(2, 2))
    batch = dmap.random_batch("hopper", 2)
    batch["reward"], batch["done"] = target, torch.ones(2)              # done: target = reward
    loss, priority = sac.critic_loss(batch)
    huber = np.array([[0.125, 0.5], [2.5, 0.03125]])
    assert float(loss) == pytest.approx(huber.mean(1).sum())
    torch.testing.assert_close(priority, torch.tensor([1.75, 0.625]))   # 0.5 (|td1| + |td2|)
    w = torch.tensor([0.5, 1.0])
    assert float(sac.critic_loss(batch, w)[0]) == pytest.approx((huber * [0.5, 1.0]).mean(1).sum())
    sac.hp.update(critic_loss="mse", per_priority="max")
    loss, priority = sac.critic_loss(batch)
    assert float(loss) == pytest.approx((np.array([[0.5, 1.0], [-3.0, 0.25]]) ** 2).mean(1).sum())
    torch.testing.assert_close(priority, torch.tensor([3.0, 1.0]))
    assert dmap.SAC("simple", "hopper", dmap.sac_hparams()).actor_opt.defaults["eps"] == 1e-7


def test_each_joint_controller_reads_only_its_own_encoding():
    torch.manual_seed(0)
    actor, _ = dmap.build_nets("dmap", "hopper")
    obs = obs_batch("hopper", b=1)
    _, E = actor.attention(obs["history"])
    jac = torch.autograd.functional.jacobian(lambda e: actor.act_from(obs, e)[0], E.detach())
    jac = jac[0, :, 0].abs().sum(-1)                     # (action i, joint j): d mean_i / d e_j
    assert (jac.diag() > 0).all()
    assert torch.count_nonzero(jac - torch.diag(jac.diag())) == 0


def test_dmap_ne_is_dmap_with_zero_encodings():
    actor, _ = dmap.build_nets("dmap", "walker")
    obs = obs_batch("walker")
    mean, log_std, extra = actor(obs, ablate=True)
    zero_mean, zero_log_std = actor.act_from(obs, torch.zeros_like(extra["E"]))
    torch.testing.assert_close((mean, log_std), (zero_mean, zero_log_std))
    assert not torch.allclose(actor(obs)[0], mean)


def test_only_the_oracle_actor_reads_the_morphology():
    for arch in dmap.ARCH_NETS:
        actor, critic = dmap.build_nets(arch, "hopper")
        assert ("morphology" in actor.inputs) == (arch == "oracle")
        assert ("morphology" in critic.inputs) == (arch != "simple")
        obs = obs_batch("hopper")
        changed = dict(obs, morphology=obs["morphology"] + 0.3)
        same = torch.equal(actor(dmap.pick(obs, actor))[0], actor(dmap.pick(changed, actor))[0])
        assert same == (arch != "oracle"), arch


@pytest.mark.parametrize("arch", list(dmap.ARCH_NETS))
def test_one_forward_call_serves_a_batch(arch):
    torch.manual_seed(0)
    actor, critic = dmap.build_nets(arch, "ant")
    obs = obs_batch("ant", b=4)
    mean, log_std, _ = actor(dmap.pick(obs, actor))
    assert mean.shape == log_std.shape == (4, 8)
    assert log_std.min() >= dmap.LOG_STD_MIN and log_std.max() <= dmap.LOG_STD_MAX
    for i in range(4):
        row = {k: v[i:i + 1] for k, v in obs.items()}
        torch.testing.assert_close(actor(dmap.pick(row, actor))[0], mean[i:i + 1], atol=1e-5, rtol=1e-5)
    q = critic(dmap.pick(obs, critic), torch.tanh(mean))
    assert q.shape == (2, 4) and not torch.equal(q[0], q[1])


@pytest.mark.parametrize("arch", list(dmap.ARCH_NETS))
def test_sac_losses_reach_every_parameter(arch):
    torch.manual_seed(0)
    sac = dmap.SAC(arch, "walker", dmap.sac_hparams())
    batch = dmap.random_batch("walker", 32, generator=torch.Generator().manual_seed(1))
    critic_loss, td = sac.critic_loss(batch)
    critic_loss.backward()
    actor_loss, alpha_loss = sac.actor_alpha_loss(batch)
    (actor_loss + alpha_loss).backward()
    for name, p in list(sac.critic.named_parameters()) + list(sac.actor.named_parameters()):
        if p.requires_grad:
            assert p.grad is not None and p.grad.abs().sum() > 0, (arch, name)
    assert sac.log_alpha.grad != 0 and td.shape == (32,)
    if arch == "rma":  # the Oracle policy is frozen: only the adaptation module learns
        assert all(p.grad is None for p in sac.actor.oracle.parameters())


def test_sac_update_moves_target_by_tau():
    torch.manual_seed(0)
    sac = dmap.SAC("simple", "hopper", dmap.sac_hparams())
    target_before = [p.clone() for p in sac.critic_target.parameters()]
    batch = dmap.random_batch("hopper", 64)
    losses, _ = sac.update(batch)
    assert all(torch.isfinite(v) for v in losses.values())
    for before, target, online in zip(target_before, sac.critic_target.parameters(), sac.critic.parameters()):
        torch.testing.assert_close(target, before + 0.005 * (online - before))
    assert sac.log_alpha.exp() < 1.0  # alpha moved (entropy above target at the start)


@pytest.mark.skipif(not dmap.PROCESS["malloc_tuned"], reason="glibc only")
def test_freed_memory_is_reused_instead_of_page_faulting():
    # An update's MB-sized temporaries are freed together at its end. Whether glibc's defaults
    # then give the pages back depends on the heap's layout (bench --what update shows the
    # cost); kept memory must be reused once the heap has grown to the burst's size.
    import resource

    def bursts():
        for _ in range(5):
            [torch.ones(1 << 20) for _ in range(16)]  # 16 x 4 MiB, freed together
    bursts()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    bursts()  # 81920 pages touched
    assert resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before < 1024


# ---------------------------------------------------------------------------------------------
# 7-8. Cells and training
# ---------------------------------------------------------------------------------------------

def smoke_cfg(env_name="hopper", arch="simple", **kw):
    return dmap.TrainConfig.for_cell(dmap.Cell(env_name, arch, 0.1, 0), "smoke", **kw)


@pytest.mark.parametrize("env_name", ENVS)
@pytest.mark.parametrize("arch", ["simple", "oracle", "tcn", "dmap"])
def test_every_arch_trains_and_writes_a_loadable_cell(tmp_path, env_name, arch):
    cfg = smoke_cfg(env_name, arch)
    d = dmap.train(cfg, tmp_path, progress=False, log=lambda *_: None)
    assert sorted(p.name for p in d.iterdir()) == [".lock", "config.json", "curve.csv", "meta.json", "policy.pt"]
    actor, stored = dmap.load_policy(d)
    assert stored == cfg.as_dict() and json.loads((d / "config.json").read_text()) == cfg.as_dict()
    meta = json.loads((d / "meta.json").read_text())
    assert meta["env_steps"] == 600 and meta["updates"] == 75 and meta["profile"] == "smoke"
    rows = (d / "curve.csv").read_text().splitlines()
    assert rows[0].split(",") == list(dmap.CURVE_COLUMNS) and len(rows) == 1 + 6


def test_the_logged_rate_is_of_the_steps_since_the_last_row(monkeypatch):
    """Before learning_starts, and in a warm start's refill, a step is ~50x faster: a rate since
    the start would overstate the rest, and a row without updates prints no time left."""
    clock = iter([0.0, 10.0, 110.0, 111.0])   # 1000 steps in 10 s, 1000 in 100 s, 1000 in 1 s
    monkeypatch.setattr(dmap.time, "perf_counter", lambda: next(clock))
    monkeypatch.setattr(dmap, "curve_row", lambda s, sac: ())
    cfg, lines = smoke_cfg(log_every=1000, env_steps=3_601_000), []
    state = types.SimpleNamespace(step=0, updates=0, recent=[], curve=[], losses={})
    report = dmap.Reporter(cfg, state, None, True, lines.append)
    for step, updates in ((1000, 250), (2000, 500), (3000, 500)):
        state.step, state.updates = step, updates
        report(None)
    assert ", 100 steps/s," in lines[0] and ", 10 steps/s," in lines[1] and ", 1000 steps/s," in lines[2], lines
    assert lines[0].endswith("; 10.0 h left at this row's rate")   # (3 601 000 - 1000) / 100 s
    assert lines[1].endswith("; 100.0 h left at this row's rate")
    assert "h left" not in lines[2]   # no updates in that row: its rate says nothing of the rest


def _weights_and_curve(d):
    state = torch.load(d / "policy.pt", weights_only=True)["actor"]
    curve = [r.split(",") for r in (d / "curve.csv").read_text().splitlines()]
    wall = curve[0].index("wall_s")
    return state, [r[:wall] + r[wall + 1:] for r in curve]


def test_two_identical_runs_give_identical_weights(tmp_path):
    cfg = smoke_cfg("hopper", "dmap")
    a = _weights_and_curve(dmap.train(cfg, tmp_path / "a", progress=False, log=lambda *_: None))
    b = _weights_and_curve(dmap.train(cfg, tmp_path / "b", progress=False, log=lambda *_: None))
    assert a[1] == b[1] and a[0].keys() == b[0].keys()
    assert all(torch.equal(a[0][k], b[0][k]) for k in a[0])


def test_a_slow_run_checkpoints_by_wall_time_too_and_its_numbers_stay_the_same(tmp_path, monkeypatch):
    cfg = smoke_cfg("hopper", "simple", checkpoint_every=10**6)   # never by env steps
    saved, real = [], dmap.Resumable.checkpoint

    def spy(run, **states):
        saved.append(run.state.step)
        real(run, **states)
    monkeypatch.setattr(dmap.Resumable, "checkpoint", spy)
    a = _weights_and_curve(dmap.train(cfg, tmp_path / "a", progress=False, log=lambda *_: None))
    assert saved == []
    monkeypatch.setattr(dmap, "CHECKPOINT_WALL_S", 0.0)   # every step is a quarter of an hour late
    b = _weights_and_curve(dmap.train(cfg, tmp_path / "b", progress=False, log=lambda *_: None))
    assert saved == list(range(2, 601, 2))
    assert a[1] == b[1] and all(torch.equal(a[0][k], b[0][k]) for k in a[0])


def test_sigterm_checkpoints_and_a_rerun_resumes(tmp_path, monkeypatch):
    args = [sys.executable, dmap.__file__, "train", "--env", "hopper", "--arch", "simple", "--profile", "smoke",
            "--env-steps", "2000", "--learning-starts", "100", "--artifacts", str(tmp_path)]
    d = tmp_path / "hopper" / "simple" / "sigma0.1" / "seed0"
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (d / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143 and "rerun the same command to resume" in err and "Traceback" not in err
    ckpt = torch.load(d / "checkpoint.pt", weights_only=True)
    step = ckpt["run"]["step"]
    assert 0 < step < 2000 and not (d / "meta.json").exists()
    last_row = ckpt["run"]["curve"][-1] if ckpt["run"]["curve"] else {"updates": 0}
    assert ckpt["run"]["losses"]["n"] == ckpt["run"]["updates"] - last_row["updates"]   # a row's losses survive
    restored = {}
    real_replay, real_sac = dmap.Replay.load_state_dict, dmap.SAC.load_state_dict

    def spy_replay(self, state):
        real_replay(self, state)
        restored["replay"] = self.state_dict()

    def spy_sac(sac, state):
        real_sac(sac, state)
        restored["sac"] = copy.deepcopy(sac.state_dict())
    monkeypatch.setattr(dmap.Replay, "load_state_dict", spy_replay)
    monkeypatch.setattr(dmap.SAC, "load_state_dict", spy_sac)
    started_at = dmap.code_version()   # what the killed run saw; the rerun "runs newer code"
    monkeypatch.setattr(dmap, "code_version", lambda: {"git_commit": "newer", "dmap_py_modified": True})
    started_on = dmap.machine()   # and the checkpoint was copied to another CPU, which says so
    elsewhere = {"cpu_model": "Another CPU", "torch_cpu_capability": "AVX2"}
    monkeypatch.setattr(dmap, "machine", lambda: elsewhere)
    lines = []
    cfg = smoke_cfg(env_steps=2000, learning_starts=100)
    dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert f"resuming at env step {step}" in lines[0]
    assert f"written on {started_on['cpu_model']}" in lines[1] and "runs on Another CPU (AVX2)" in lines[1]
    for key, value in ckpt["replay"]["data"].items():
        assert torch.equal(restored["replay"]["data"][key], value)
    assert restored["sac"]["critic_opt"]["state"][0]["exp_avg"].equal(ckpt["sac"]["critic_opt"]["state"][0]["exp_avg"])
    assert restored["sac"]["actor_opt"]["state"][0]["step"] == ckpt["sac"]["actor_opt"]["state"][0]["step"]
    rows = [int(r.split(",")[0]) for r in (d / "curve.csv").read_text().splitlines()[1:]]
    assert rows == list(range(100, 2001, 100))   # nothing lost, nothing twice
    assert not (d / "checkpoint.pt").exists() and (d / "meta.json").exists()
    meta = json.loads((d / "meta.json").read_text())
    assert (meta["git_commit"], meta["dmap_py_modified"]) == (started_at["git_commit"], started_at["dmap_py_modified"])
    assert meta["resumes"] == [{"env_step": step, "git_commit": "newer", "dmap_py_modified": True, "machine": elsewhere}]
    assert meta["started_on"] == started_on and meta["machine"] == elsewhere
    [row] = dmap.cell_rows(dmap.Artifacts(tmp_path))
    assert row["cpu"] == f"{started_on['cpu_model']}, {started_on['torch_cpu_capability']} then Another CPU, AVX2"


def _process_group(pgid):
    """The live processes of a process group (zombies are dead: a container's init may not reap them)."""
    found = []
    for p in filter(str.isdigit, os.listdir("/proc")):
        try:
            state, _, group = open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()[:3]
        except OSError:
            continue
        if group == str(pgid) and state != "Z":
            found.append(p)
    return found


def test_the_code_version_is_that_of_the_dmap_py_this_process_loaded(monkeypatch):
    version = dmap.code_version()
    assert version["dmap_py_sha256"] == hashlib.sha256(Path(dmap.__file__).read_bytes()).hexdigest()
    if version["git_commit"] is None:
        pytest.skip("not a git checkout")
    edited = subprocess.run(["git", "-C", str(dmap.ROOT), "status", "--porcelain", "--", "dmap.py"],
                            capture_output=True, text=True).stdout.strip() != ""
    assert version["dmap_py_modified"] == edited
    monkeypatch.setattr(dmap, "LOADED_GIT_BLOB", "0" * 40)   # code that a commit since then replaced on disk
    assert dmap.code_version()["dmap_py_modified"] is True


def test_env_workers_die_with_a_killed_trainer_and_print_nothing(tmp_path):
    args = [sys.executable, dmap.__file__, "train", "--env", "hopper", "--arch", "simple", "--profile", "smoke",
            "--env-steps", "4000", "--artifacts", str(tmp_path)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    d = tmp_path / "hopper" / "simple" / "sigma0.1" / "seed0"
    deadline = time.time() + 120
    while not (d / "checkpoint.pt").exists() and time.time() < deadline:
        time.sleep(0.05)
    workers = [p for p in _process_group(proc.pid) if p != str(proc.pid)]
    assert workers                                                     # the env workers are running
    proc.kill()
    _, err = proc.communicate(timeout=60)
    time.sleep(1.0)
    assert _process_group(proc.pid) == [] and "Traceback" not in err and "BrokenPipe" not in err


@pytest.mark.skipif(sys.platform != "linux", reason="PR_SET_PDEATHSIG is Linux's")
def test_a_signal_during_the_final_save_writes_the_cell_and_still_stops(tmp_path, monkeypatch):
    real = dmap.finish_cell

    def save_then_sigterm(*args, **kw):   # the signal lands while the cell's files are written
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kw)
    monkeypatch.setattr(dmap, "finish_cell", save_then_sigterm)
    with pytest.raises(dmap.Interrupted, match="during the final save; the cell is complete") as stop:
        dmap.train(smoke_cfg(), tmp_path, progress=False, log=lambda *_: None)
    assert stop.value.signum == signal.SIGTERM   # the CLI exits 143
    d = dmap.Artifacts(tmp_path).dir(smoke_cfg().cell)
    assert (d / "meta.json").exists() and not (d / "checkpoint.pt").exists()
    dmap.Artifacts(tmp_path).intact(smoke_cfg().cell)


def test_starting_env_workers_leaves_the_trainers_own_signals_and_life_alone():
    """AsyncVectorEnv builds one env in the trainer for its spaces: the worker setup must not run
    there (it made the trainer ignore SIGTERM and die with its parent shell, e.g. under nohup)."""
    import ctypes
    before = signal.getsignal(signal.SIGTERM)
    rollout = dmap.Rollout("hopper", 0.1, 2, 0)
    try:
        death_signal = ctypes.c_int()
        ctypes.CDLL(None).prctl(2, ctypes.byref(death_signal))   # PR_GET_PDEATHSIG
        assert signal.getsignal(signal.SIGTERM) == before and death_signal.value == 0
    finally:
        rollout.close()


def test_rma_phase2_checkpoints_on_sigterm_and_a_rerun_resumes(tmp_path):
    dmap.train(smoke_cfg(arch="oracle"), tmp_path, progress=False, log=lambda *_: None)
    cfg = smoke_cfg(arch="rma", rma_rounds=8)
    code = ("import sys, dmap\n"
            "cfg = dmap.TrainConfig.for_cell(dmap.Cell('hopper', 'rma', 0.1, 0), 'smoke', rma_rounds=8)\n"
            f"try:\n    dmap.train(cfg, {str(tmp_path)!r}, progress=False, log=print)\n"
            f"except dmap.Interrupted as e:\n    sys.exit(128 + e.signum)")
    d = tmp_path / "hopper" / "rma" / "sigma0.1" / "seed0"
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=os.path.dirname(dmap.__file__),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (d / "checkpoint.pt").exists() and time.time() < deadline:   # round 1 is done
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    saved = (d / "checkpoint.pt").read_bytes()
    checkpoint = torch.load(d / "checkpoint.pt", weights_only=True)
    run = checkpoint["run"]
    assert 1 <= run["round"] < 8 and not (d / "meta.json").exists()
    oracle = json.loads((tmp_path / "hopper" / "oracle" / "sigma0.1" / "seed0" / "meta.json").read_text())
    assert run["oracle_sha256"] == oracle["policy_sha256"]
    checkpoint["run"]["oracle_sha256"] = "0" * 64    # as if the Oracle had been retrained since
    torch.save(checkpoint, d / "checkpoint.pt")
    with pytest.raises(dmap.DmapError, match="retrained after this RMA run began"):
        dmap.train(cfg, tmp_path, progress=False, log=lambda *_: None)
    (d / "checkpoint.pt").write_bytes(saved)
    lines = []
    dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert f"resuming RMA phase 2 at round {run['round'] + 1}" in lines[0]
    rounds = [int(r.split(",")[0]) for r in (d / "curve.csv").read_text().splitlines()[1:]]
    assert rounds == list(range(8))   # nothing lost, nothing twice
    meta = json.loads((d / "meta.json").read_text())
    assert [r["env_step"] for r in meta["resumes"]] == [run["step"]] and not (d / "checkpoint.pt").exists()


def test_finished_cell_is_skipped_and_a_changed_config_refused(tmp_path):
    cfg = smoke_cfg()
    d = dmap.train(cfg, tmp_path, progress=False, log=lambda *_: None)
    before = (d / "policy.pt").read_bytes()
    lines = []
    dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert "skipped" in lines[0] and (d / "policy.pt").read_bytes() == before
    with pytest.raises(dmap.DmapError, match=r"utd: stored 0.25 != asked 0.5.*--force"):
        dmap.train(smoke_cfg(utd=0.5), tmp_path, progress=False, log=lambda *_: None)
    dmap.train(smoke_cfg(utd=0.5), tmp_path, force=True, progress=False, log=lambda *_: None)
    assert json.loads((d / "config.json").read_text())["utd"] == 0.5


def test_a_body_s_own_budget_is_part_of_its_cells_config(tmp_path, monkeypatch):
    medium = {e: dmap.TrainConfig.for_cell(dmap.Cell(e, "simple", 0.3, 0), "medium").env_steps for e in ENVS}
    assert medium == {e: dmap.ENV[e].env_steps.get("medium", dmap.PROFILES["medium"]["env_steps"]) for e in ENVS}
    assert medium["hopper"] == 1_000_000 and medium["walker"] > 1_000_000
    cfg = smoke_cfg()
    dmap.train(cfg, tmp_path, progress=False, log=lambda *_: None)
    artifacts = dmap.Artifacts(tmp_path)
    assert artifacts.trained(cfg.cell, "smoke") is not None
    cost = dmap._train_cpu_s(cfg.cell, "smoke")
    # the same cell once its body needs more steps at this profile: a pilot, no longer the profile's cell
    monkeypatch.setitem(dmap.ENV, "hopper", dataclasses.replace(dmap.ENV["hopper"], env_steps={"smoke": 800}))
    assert smoke_cfg().env_steps == 800 and artifacts.trained(cfg.cell, "smoke") is None
    assert "; Hopper 800 env steps" in dmap._budget_words("smoke", ["walker", "hopper"])
    assert dmap._train_cpu_s(cfg.cell, "smoke") == pytest.approx(cost * 800 / 600)
    with pytest.raises(dmap.DmapError, match=r"env_steps: stored 600 != asked 800\) \(a finished run cannot take a new budget"):
        dmap.train(smoke_cfg(), tmp_path, progress=False, log=lambda *_: None)


def _stopped_at_400_steps(root):
    """A smoke run stopped at its end (400 env steps), before its cell was saved: its last
    checkpoint.pt and warmstart.pt kept, as a signal there would leave them. Its cell directory."""
    class Stopped(Exception):
        pass

    def stop_before_the_save(self, *args, **kw):
        raise Stopped
    with pytest.MonkeyPatch.context() as patch, pytest.raises(Stopped):
        patch.setattr(dmap.Resumable, "finish", stop_before_the_save)
        dmap.train(smoke_cfg(env_steps=400), root, progress=False, log=lambda *_: None)
    return dmap.Artifacts(root).dir(smoke_cfg().cell)


def test_a_stopped_run_given_a_larger_budget_goes_on_from_its_checkpoint(tmp_path):
    d = _stopped_at_400_steps(tmp_path)
    assert torch.load(d / "checkpoint.pt", weights_only=True)["run"]["step"] == 400
    with pytest.raises(dmap.DmapError, match=r"env_steps: stored 400 != asked 200"):   # past the new budget
        dmap.train(smoke_cfg(env_steps=200, learning_starts=100), tmp_path, progress=False, log=lambda *_: None)
    lines = []
    dmap.train(smoke_cfg(env_steps=800), tmp_path, progress=False, log=lines.append)
    assert "resuming at env step 400" in lines[0] and "budget changed from 400 to 800 env steps" in lines[0]
    rows = [int(r.split(",")[0]) for r in (d / "curve.csv").read_text().splitlines()[1:]]
    assert rows == list(range(100, 801, 100))   # nothing lost, nothing twice
    meta = json.loads((d / "meta.json").read_text())
    assert meta["env_steps"] == 800 and meta["resumes"][0]["env_steps_before"] == 400
    assert json.loads((d / "config.json").read_text())["env_steps"] == 800


def test_a_run_goes_on_from_its_warmstart_where_its_checkpoint_is_gone(tmp_path):
    """A clone on another machine holds warmstart.pt (small enough to commit) but not checkpoint.pt:
    the run goes on from its weights, optimisers, RNG and counters; the empty replay buffer refills
    with the policy's own learning_starts steps before the updates go on, and those steps owe none.
    Two such runs give the same numbers, and meta.json says the run was warm-started."""
    d = _stopped_at_400_steps(tmp_path / "a")
    full, warm = (torch.load(d / name, weights_only=True) for name in ("checkpoint.pt", "warmstart.pt"))
    assert sorted(warm) == ["config", "rng", "run", "sac"] and "replay" in full
    assert all(warm["run"][k] == full["run"][k] for k in ("step", "updates", "credit", "episodes", "code"))
    (d / "checkpoint.pt").unlink()   # what a clone of the repository has
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    [row] = dmap.cell_rows(dmap.Artifacts(tmp_path / "a"))
    assert row["state"] == "stopped: 400 env steps in its curve; its train command goes on from its warmstart.pt " \
                           "(a warm start: the replay buffer refilled)"
    assert (row["profile"], row["precision"], row["env_steps"]) == ("smoke", "fp32", 400)   # read from warmstart.pt
    assert dmap.stopped_run(dmap.Artifacts(tmp_path / "a"), smoke_cfg().cell, "smoke")[0] == pytest.approx(400 / 600)
    out = run_cli("reproduce", "--envs", "hopper", "--archs", "simple", "--sigmas", "0.1", "--seeds", "0", "--profile",
                  "smoke", "--tables", "tab:simple_oracle", "--out", str(tmp_path / "t"), "--artifacts", str(tmp_path / "a"))
    assert "hopper/simple/sigma0.1/seed0 goes on from its warmstart.pt (a warm start: the replay buffer refilled); " \
           "its curve: 400 of 600 env steps" in out.stdout, out.stdout
    cfg, runs = smoke_cfg(env_steps=1000), {}   # learning_starts 300: the updates wait until step 700
    b = dmap.Artifacts(tmp_path / "b").dir(cfg.cell)
    (b / "checkpoint.pt").write_bytes(b"truncated")   # a broken checkpoint hides the warm start: the error says so
    with pytest.raises(dmap.DmapError, match="corrupt or truncated.*goes on from the warmstart.pt beside it"):
        dmap.train(cfg, tmp_path / "b", progress=False, log=lambda *_: None)
    (b / "checkpoint.pt").unlink()
    for name in ("a", "b"):
        lines = []
        runs[name] = _weights_and_curve(dmap.train(cfg, tmp_path / name, progress=False, log=lines.append))
    assert "resuming at env step 400" in lines[0] and "from warmstart.pt, without replay: a warm start" in lines[0]
    assert "refills with the next 300 env steps" in lines[1] and "updates go on at env step 700" in lines[1]
    assert runs["a"][1] == runs["b"][1] and all(torch.equal(runs["a"][0][k], runs["b"][0][k]) for k in runs["a"][0])
    header, *rows = runs["a"][1]
    updates = {int(r[0]): int(r[header.index("updates")]) for r in rows}
    before = full["run"]["updates"]
    assert list(updates) == list(range(100, 1001, 100))   # nothing lost, nothing twice
    assert [updates[s] for s in (500, 600, 700)] == [before] * 3 and updates[1000] == before + 75
    meta = json.loads((d / "meta.json").read_text())
    assert meta["updates"] == before + 75 and meta["resumes"][0]["warm_start"] is True
    assert meta["resumes"][0]["env_step"] == 400 and not (d / "warmstart.pt").exists()


def test_force_clears_a_finished_cell_and_resumes_its_own_stopped_run(tmp_path):
    cfg, artifacts = smoke_cfg(), dmap.Artifacts(tmp_path)
    d = artifacts.dir(cfg.cell)
    d.mkdir(parents=True)
    for name in ("meta.json", "policy.pt", "config.json", "curve.csv", "eval_sigma0.1.json", "eval_sigma0.3_bodies3.json"):
        (d / name).write_text("{}")
    assert artifacts.retrain(cfg) == "new" and sorted(p.name for p in d.iterdir()) == []   # old results and all
    torch.save({"config": cfg.as_dict()}, d / "checkpoint.pt")    # a forced run, stopped: the same command resumes
    assert artifacts.retrain(cfg) == "resume" and (d / "checkpoint.pt").exists()
    assert artifacts.retrain(smoke_cfg(utd=0.5)) == "new" and not (d / "checkpoint.pt").exists()   # another config
    torch.save({"config": cfg.as_dict()}, d / "warmstart.pt")    # only its warm start came back: the same
    assert artifacts.retrain(cfg) == "warm" and (d / "warmstart.pt").exists()


def test_a_squared_error_cell_is_refused_for_a_huber_config(tmp_path):
    d = dmap.train(smoke_cfg(critic_loss="mse"), tmp_path, progress=False, log=lambda *_: None)
    with pytest.raises(dmap.DmapError, match=r"critic_loss: stored 'mse' != asked 'huber'"):
        dmap.train(smoke_cfg(), tmp_path, progress=False, log=lambda *_: None)
    # a config written before the key existed was trained with the legacy SAC
    stored = json.loads((d / "config.json").read_text())
    legacy = {k: v for k, v in stored.items() if k not in dmap.LEGACY_CONFIG}
    assert dmap.config_diff(legacy, smoke_cfg(critic_loss="mse", per_priority="max", per_weights="batch",
                                              adam_eps=1e-8).as_dict()) == []
    assert "critic_loss" in dmap.config_diff(legacy, smoke_cfg().as_dict())
    with pytest.raises(dmap.DmapError, match="attention applies to dmap only"):
        smoke_cfg(attention="released")
    with pytest.raises(dmap.DmapError, match="--precision bf16 applies to tcn and dmap, not simple"):
        smoke_cfg(precision="bf16")
    # bf16 that would never run is refused, not recorded: RMA's batches of 32, a batch_size below 64
    with pytest.raises(dmap.DmapError, match="RMA phase 2 fits its adapter on batches of 32"):
        smoke_cfg(arch="rma", precision="bf16")
    with pytest.raises(dmap.DmapError, match="batch_size 32 would run fp32"):
        smoke_cfg(arch="dmap", precision="bf16", batch_size=32)
    with pytest.raises(dmap.DmapError, match="unknown critic_loss"):
        smoke_cfg(critic_loss="l1")
    rows = (d / "curve.csv").read_text().splitlines()
    assert "train_speed" in rows[0].split(",")


def test_precision_is_part_of_the_cell_and_a_cpu_without_bf16_falls_back(tmp_path, monkeypatch):
    few = {"env_steps": 320, "learning_starts": 300}   # 5 updates: bf16 may be emulated (AVX2: slow)
    cfg = dmap.TrainConfig.for_cell(dmap.Cell("hopper", "dmap", 0.1, 0), "smoke", precision="bf16", **few)
    lines = []
    d = dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert "precision bf16" in lines[0] and dmap.load_policy(d)[0].precision == "bf16"
    with pytest.raises(dmap.DmapError, match=r"precision: stored 'bf16' != asked 'fp32'"):
        dmap.train(dmap.TrainConfig.for_cell(dmap.Cell("hopper", "dmap", 0.1, 0), "smoke", precision="fp32", **few),
                   tmp_path, progress=False, log=lambda *_: None)
    monkeypatch.setattr(dmap, "native_bf16", lambda device_type="cpu": False)
    cfg = dmap.TrainConfig.for_cell(dmap.Cell("hopper", "dmap", 0.1, 1), "smoke", **few)
    assert cfg.precision == "fp32"
    lines = []
    dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert "precision fp32 (this cpu has no native bf16" in lines[0]
    monkeypatch.setattr(dmap, "native_bf16", lambda device_type="cpu": True)
    assert [smoke_cfg(arch=a).precision for a in ("oracle", "tcn", "dmap")] == \
        ["fp32", "bf16", "bf16"]                                    # bf16 only where the bench measured a gain
    assert smoke_cfg(arch="dmap", batch_size=32).precision == "fp32"   # bf16 would not apply to its batches


def test_a_run_keeps_its_precision_and_conv_on_a_machine_with_other_defaults(tmp_path, monkeypatch):
    """Started without native bf16 (fp32, banded), stopped, then run where bf16 is native: it goes
    on fp32 and banded, and is done there too; a flag that asks otherwise is refused; --force
    takes the machine's defaults."""
    class Stopped(Exception):
        pass

    def stop_before_the_save(self, *args, **kw):
        raise Stopped
    artifacts, cell, quiet = dmap.Artifacts(tmp_path), dmap.Cell("hopper", "dmap", 0.1, 0), lambda *_: None
    monkeypatch.setattr(dmap, "native_bf16", lambda device_type="cpu": False)
    real_finish = dmap.Resumable.finish
    monkeypatch.setattr(dmap.Resumable, "finish", stop_before_the_save)
    with pytest.raises(Stopped):
        dmap.train(dmap.config_to_train(artifacts, cell, "smoke"), tmp_path, progress=False, log=quiet)
    monkeypatch.setattr(dmap.Resumable, "finish", real_finish)
    monkeypatch.setattr(dmap, "native_bf16", lambda device_type="cpu": True)
    lines = []
    cfg = dmap.config_to_train(artifacts, cell, "smoke", log=lines.append)
    assert (cfg.precision, cfg.conv) == ("fp32", "banded")
    assert "goes on with precision fp32, conv banded, as its run started (this machine's default: bf16, conv1d)" \
        in lines[0]
    d = dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert "resuming at env step 600" in lines[1]
    assert any("precision fp32 (asked for, or as the run it resumes started)" in line for line in lines)
    stored = json.loads((d / "config.json").read_text())
    assert (stored["precision"], stored["conv"]) == ("fp32", "banded")
    lines = []
    assert dmap.train(dmap.config_to_train(artifacts, cell, "smoke", log=lines.append), tmp_path, progress=False,
                      log=lines.append) == d and len(lines) == 1 and "already trained" in lines[0]
    with pytest.raises(dmap.DmapError, match=r"another config \(precision: stored 'fp32' != asked 'bf16'\)"):
        dmap.train(dmap.config_to_train(artifacts, cell, "smoke", precision="bf16"), tmp_path, progress=False, log=quiet)
    assert (dmap.config_to_train(artifacts, cell, "smoke", force=True).precision,
            dmap.config_to_train(artifacts, cell, "smoke", force=True).conv) == ("bf16", "conv1d")


def test_a_stopped_run_goes_on_in_another_precision_when_asked_and_says_so(tmp_path, monkeypatch):
    """`train --precision bf16` on a run stopped in fp32 (here: one given a longer budget; 50
    updates in bf16, which an AVX2 CPU emulates) goes on in bf16 from its step, says so, and its
    meta.json and `cells` row keep the history; without the flag it then goes on in bf16, as it
    last ran. A finished cell still refuses another precision."""
    class Stopped(Exception):
        pass

    def stop_before_the_save(self, *args, **kw):
        raise Stopped
    artifacts, cell, quiet = dmap.Artifacts(tmp_path), dmap.Cell("hopper", "dmap", 0.1, 0), lambda *_: None
    real_finish = dmap.Resumable.finish
    monkeypatch.setattr(dmap.Resumable, "finish", stop_before_the_save)
    with pytest.raises(Stopped):
        dmap.train(dmap.config_to_train(artifacts, cell, "smoke", precision="fp32"), tmp_path, progress=False, log=quiet)
    conv = dmap.config_to_train(artifacts, cell, "smoke").conv
    lines = []
    with pytest.raises(Stopped):
        dmap.train(dmap.config_to_train(artifacts, cell, "smoke", precision="bf16", env_steps=700, checkpoint_every=100),
                   tmp_path, progress=False, log=lines.append)
    assert any("goes on in precision bf16 from env step 600 (so far precision fp32), as asked" in line for line in lines)
    monkeypatch.setattr(dmap.Resumable, "finish", real_finish)
    cfg = dmap.config_to_train(artifacts, cell, "smoke", env_steps=800, log=quiet)
    assert cfg.precision == "bf16"                                  # as it last ran
    lines = []
    d = dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert not any("goes on in" in line for line in lines)
    meta = json.loads((d / "meta.json").read_text())
    assert meta["how_it_ran"] == [{"from_env_step": 0, "precision": "fp32", "conv": conv},
                                  {"from_env_step": 600, "precision": "bf16", "conv": conv}]
    assert json.loads((d / "config.json").read_text())["precision"] == "bf16"
    assert dmap.read_curve(d / "curve.csv")["env_step"][-1] == 800
    row = next(r for r in dmap.cell_rows(artifacts) if r["cell"] == "hopper/dmap/sigma0.1/seed0")
    assert (row["precision"], row["conv"]) == ("fp32 then bf16 (from 600)", conv)
    with pytest.raises(dmap.DmapError, match=r"another config \(precision: stored 'bf16' != asked 'fp32'\)"):
        dmap.train(dmap.config_to_train(artifacts, cell, "smoke", precision="fp32", env_steps=800), tmp_path,
                   progress=False, log=quiet)


def test_conv_is_part_of_the_cell_chosen_by_the_cpu_and_honoured_by_every_path(tmp_path, monkeypatch):
    monkeypatch.setattr(dmap, "native_bf16", lambda device_type="cpu": False)
    assert [dmap.default_conv(a) for a in ("tcn", "rma", "dmap")] == ["conv1d", "conv1d", "banded"]
    assert dmap.default_conv("dmap", "cuda") == "conv1d" and "conv" not in smoke_cfg().as_dict()
    cfg = smoke_cfg(arch="dmap")
    lines = []
    d = dmap.train(cfg, tmp_path, progress=False, log=lines.append)
    assert "fp32 conv banded" in lines[0] and json.loads((d / "config.json").read_text())["conv"] == "banded"
    actor, _ = dmap.load_policy(d)
    assert actor.conv_impl == "banded"                                   # evaluation runs what trained
    with pytest.raises(dmap.DmapError, match=r"conv: stored 'banded' != asked 'conv1d'"):
        dmap.train(smoke_cfg(arch="dmap", conv="conv1d"), tmp_path, progress=False, log=lambda *_: None)
    monkeypatch.setattr(dmap, "native_bf16", lambda device_type="cpu": True)
    assert smoke_cfg(arch="dmap").conv == "conv1d"                     # where bf16 is native: unchanged
    assert dmap.Artifacts(tmp_path).trained(cfg.cell, "smoke") == d     # a result of its profile anywhere
    assert dmap.net_options({"arch": "dmap"})["conv"] == "conv1d"       # cells from before the key
    with pytest.raises(dmap.DmapError, match="conv applies to tcn, rma, dmap only"):
        smoke_cfg(conv="banded")
    # the same weights: banded from BANDED_MIN_BATCH samples (update, eval), Conv1d below (acting)
    nets = {conv: dmap.build_nets("dmap", "hopper", conv=conv)[0] for conv in dmap.CONVS}
    for net in nets.values():
        net.load_state_dict(actor.state_dict())
    for b, tol in ((dmap.BANDED_MIN_BATCH, 1e-6), (2, 0)):
        obs = obs_batch("hopper", b=b)
        with torch.no_grad():
            means = [nets[conv](obs)[0] for conv in dmap.CONVS]
        torch.testing.assert_close(means[1], means[0], atol=tol, rtol=tol)
        assert torch.equal(*means) == (b < dmap.BANDED_MIN_BATCH)     # each path ran what it says


def test_misuse_typed_config_empty_list_items_corrupt_policy_and_curve_are_clear(tmp_path):
    cfg = smoke_cfg()
    d = dmap.train(cfg, tmp_path, progress=False, log=lambda *_: None)
    config = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text(json.dumps(config | {"env_steps": "600"}))   # a wrongly typed value
    artifacts = dmap.Artifacts(tmp_path)
    assert artifacts.state(cfg.cell, "smoke", 2) == "broken"                     # listed with its --force line
    assert "env_steps is '600', not a JSON int: retrain the cell with --force" in artifacts.problem(cfg.cell)
    (d / "config.json").write_text(json.dumps(config))
    for bad in ("0.3,,0.5", "0.3,"):
        with pytest.raises(dmap.DmapError, match="empty item in the sigma list"):
            dmap._list(bad, float, dmap.SIGMAS_TRAIN, "sigma")
    curve = (d / "curve.csv").read_text()
    (d / "curve.csv").write_text(curve + "1,2\n")
    with pytest.raises(dmap.DmapError, match=r"curve.csv is corrupt \(Line #\d+ \(got 2 columns"):
        dmap.read_curve(d / "curve.csv")
    (d / "policy.pt").write_bytes((d / "policy.pt").read_bytes()[:100])
    with pytest.raises(dmap.DmapError, match="retrain the cell with --force") as e:
        dmap.check_policy_file(d, load=True)
    assert "checkpoint" not in str(e.value)                                       # a policy is no checkpoint
    with pytest.raises(dmap.DmapError, match="truncated.*restore it from git, or retrain the cell with --force"):
        dmap._torch_load(d / "policy.pt", fix=dmap.POLICY_FIX)


def test_threads_default_to_one_per_process():
    assert dmap.DEFAULT_THREADS == 1
    assert re.search(r"--threads INTEGER +Torch threads.\s+\[default: 1\]", run_cli("train", "--help").stdout)


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    real_update, calls = dmap.SAC.update, {"n": 0}

    def poisoned(self, batch, weights=None):
        losses, td = real_update(self, batch, weights)
        calls["n"] += 1
        if calls["n"] > 60:
            losses["critic_loss"] = torch.tensor(float("nan"))
        return losses, td
    monkeypatch.setattr(dmap.SAC, "update", poisoned)
    with pytest.raises(dmap.DmapError, match="loss became nan.*last good checkpoint"):
        dmap.train(smoke_cfg(checkpoint_every=100), tmp_path, progress=False, log=lambda *_: None)
    d = tmp_path / "hopper" / "simple" / "sigma0.1" / "seed0"
    ckpt = torch.load(d / "checkpoint.pt", weights_only=True)
    assert ckpt["run"]["updates"] <= 60 and not (d / "meta.json").exists()
    assert all(torch.isfinite(v).all() for v in ckpt["sac"]["actor"].values())


def test_train_config_owns_the_options_and_the_keys_of_each_arch():
    """`train`'s options are generated from TrainConfig; config.json holds only the arch's keys."""
    help_text = run_cli("train", "--help").stdout
    options = [f.name for f in dataclasses.fields(dmap.TrainConfig) if f.metadata.get("help")]
    assert options and all(dmap.flag(name) in help_text for name in options)
    dmap_cfg = dmap.TrainConfig.for_cell(dmap.Cell("hopper", "dmap", 0.3, 0), "quick", utd=0.1)
    assert dmap_cfg.utd == 0.1 and dmap_cfg.attention == "formula" and "rma_lr" not in dmap_cfg.as_dict()
    simple = dmap.TrainConfig.for_cell(dmap.Cell("hopper", "simple", 0.3, 0), "quick").as_dict()
    assert "attention" not in simple and simple["gamma"] == 0.995 and simple["env_steps"] == 200_000
    assert dmap.TrainConfig.for_cell(dmap.Cell("hopper", "rma", 0.3, 0), "smoke").rma_rounds == 2
    with pytest.raises(dmap.DmapError, match="--utd must be a positive finite number"):
        dataclasses.replace(dmap_cfg, utd=0)                                  # every config is validated
    for bad, message in (({"utd": float("nan")}, "--utd must be a positive finite"),   # not hours later
                         ({"adam_eps": float("inf")}, "--adam-eps must be a positive finite"),
                         ({"num_envs": 1000}, "--num-envs must be at most 256"),
                         ({"learning_starts": dmap_cfg.env_steps}, "--learning-starts must be in 0..")):
        with pytest.raises(dmap.DmapError, match=message):
            dataclasses.replace(dmap_cfg, **bad)
    with pytest.raises(dmap.DmapError, match="seed must be an integer in 0..2147483647"):
        dmap.Cell("hopper", "dmap", 0.3, 10**23)                          # torch.manual_seed would overflow
    with pytest.raises(dmap.DmapError, match="longer than 10000"):
        dmap._list("0-1000000000", int, what="seed")                       # a typo, not a hang


def test_train_bad_input_is_one_clear_line(tmp_path):
    base = ["train", "--profile", "smoke", "--artifacts", str(tmp_path)]
    for args, message in ((["--env", "hopper", "--arch", "mlp"], "cannot be trained"),
                          (["--env", "hopper", "--arch", "dmap-ne"], "ablate"),
                          (["--env", "mouse", "--arch", "simple"], "unknown env"),
                          (["--env", "hopper", "--arch", "simple", "--sigma", "1.0"], "sigma"),
                          (["--env", "hopper", "--arch", "simple", "--env-steps", "0"], "--env-steps"),
                          (["--env", "hopper", "--arch", "simple", "--env-steps", "1"], "multiple of --num-envs"),
                          (["--env", "hopper", "--arch", "simple", "--utd", "-1"], "utd"),
                          (["--env", "hopper", "--arch", "simple", "--buffer-size", str(10**12)], "GiB of replay")):
        out = run_here(*base, *args)
        assert out.returncode != 0 and "Traceback" not in out.stderr, args
        assert len(out.stderr.strip().splitlines()) == 1 and message in out.stderr, (args, out.stderr)
    d = tmp_path / "hopper" / "simple" / "sigma0.1" / "seed0"
    d.mkdir(parents=True)
    (d / "checkpoint.pt").write_bytes(b"PK\x03\x04 truncated")
    out = run_here(*base, "--env", "hopper", "--arch", "simple")
    assert out.returncode != 0 and "corrupt or truncated" in out.stderr and "Traceback" not in out.stderr
    assert (d / "checkpoint.pt").read_bytes() == b"PK\x03\x04 truncated"  # nothing overwritten
    (d / "checkpoint.pt").unlink()
    assert run_here(*base, "--env", "hopper", "--arch", "simple").returncode == 0
    policy = (d / "policy.pt").read_bytes()
    (d / "policy.pt").write_bytes(policy[: len(policy) // 2])
    out = run_here(*base, "--env", "hopper", "--arch", "simple")
    assert out.returncode != 0 and "policy.pt" in out.stderr and "--force" in out.stderr
    assert len((d / "policy.pt").read_bytes()) == len(policy) // 2
    with pytest.raises(dmap.DmapError, match="policy.pt"):
        dmap.load_policy(d)


# ---------------------------------------------------------------------------------------------
# 9-10. Evaluation, statistics and the reproduce grid
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def trained_cells(tmp_path_factory):
    """Smoke cells of hopper sigma 0.3, seed 0: dmap, and rma on top of its oracle."""
    root = tmp_path_factory.mktemp("cells")
    for arch in ("dmap", "rma"):
        cfg = dmap.TrainConfig.for_cell(dmap.Cell("hopper", arch, 0.3, 0), "smoke")
        dmap.train(cfg, root, progress=False, log=lambda *_: None)
    return root


def test_a_body_is_evaluated_the_same_alone_or_in_a_batch(trained_cells):
    actor, _ = dmap.load_policy(dmap.Artifacts(trained_cells).dir(dmap.Cell("hopper", "dmap", 0.3, 0)))
    bodies = dmap.load_testset("hopper", 0.3)[0][:3]
    together = dmap.evaluate_bodies(actor, "hopper", bodies, range(3))
    alone = dmap.evaluate_bodies(actor, "hopper", bodies[1:2], [1])
    for key in ("returns", "lengths", "distances", "speeds"):
        assert together[key][1] == alone[key][0], key


def test_traces_come_from_the_same_batched_episodes_as_eval(trained_cells):
    """The figures' traces are eval's episodes: same returns, a step per trace row, K per step;
    with a mid-episode switch, the half before it is the unswitched episode."""
    actor, _ = dmap.load_policy(dmap.Artifacts(trained_cells).dir(dmap.Cell("hopper", "dmap", 0.3, 0)))
    bodies = dmap.load_testset("hopper", 0.3)[0][:3]
    plain = dmap.evaluate_bodies(actor, "hopper", bodies, range(3), max_episode_steps=80)
    traced = dmap.evaluate_bodies(actor, "hopper", bodies, range(3), max_episode_steps=80, trace=True)
    assert np.array_equal(plain["returns"], traced["returns"])
    n_s, n_a, _ = dmap.ENV["hopper"].dims
    for tr, ret, length in zip(traced["traces"], plain["returns"], plain["lengths"]):
        assert tr["reward"].sum() == pytest.approx(ret) and len(tr["speed"]) == length
        assert tr["x"].shape == (length, n_s + n_a) and tr["K"].shape == (length, n_s + n_a, n_a)
    switched = dmap.trace_bodies(actor, "hopper", bodies, 80, switch_bodies=bodies[::-1])
    assert len(switched) == 3 and all(np.array_equal(s["reward"][:40], tr["reward"][:40])
                                      for s, tr in zip(switched, traced["traces"]) if len(tr["reward"]) >= 40)

def test_a_policy_that_does_nothing_has_speed_zero():
    class Still(torch.nn.Module):
        inputs = ("state",)

        def forward(self, obs):   # zero torques: Half Cheetah slumps where it stands (never terminates)
            return torch.zeros(len(obs["state"]), 6), torch.zeros(len(obs["state"]), 6), {}
    out = dmap.evaluate_bodies(Still(), "half_cheetah", dmap.load_testset("half_cheetah", 0.3)[0][:4], range(4),
                               max_episode_steps=200)
    assert (out["lengths"] == 200).all() and (np.abs(out["speeds"]) < 0.15).all()
    assert np.median(np.abs(out["speeds"])) < 0.05


def test_rma_phase2_lowers_its_loss_and_keeps_the_oracle_frozen(trained_cells):
    d = dmap.Artifacts(trained_cells).dir(dmap.Cell("hopper", "rma", 0.3, 0))
    rounds = [r.split(",") for r in (d / "curve.csv").read_text().splitlines()]
    loss = [float(r[rounds[0].index("regression_loss")]) for r in rounds[1:]]
    assert len(loss) == 2 and loss[-1] < loss[0]
    oracle = torch.load(dmap.Artifacts(trained_cells).dir(dmap.Cell("hopper", "oracle", 0.3, 0)) / "policy.pt",
                        weights_only=True)
    rma = torch.load(d / "policy.pt", weights_only=True)["actor"]
    for key, value in oracle["actor"].items():
        assert torch.equal(rma[f"oracle.{key}"], value), key
    assert json.loads((d / "meta.json").read_text())["oracle_policy_sha256"] == json.loads(
        (d.parent.parent.parent / "oracle" / "sigma0.3" / "seed0" / "meta.json").read_text())["policy_sha256"]


def test_dmap_ne_uses_the_dmap_weights_and_differs(trained_cells):
    for arch in ("dmap", "dmap-ne"):
        dmap.evaluate_cell(trained_cells, dmap.Cell("hopper", arch, 0.3, 0), [0.3], n_bodies=3, log=lambda *_: None)
    files = {a: json.loads(dmap.Artifacts(trained_cells).eval_path(dmap.Cell("hopper", a, 0.3, 0), 0.3, 3)
                           .read_text())
             for a in ("dmap", "dmap-ne")}
    assert len(files["dmap"]["speeds"]) == 3 and len(files["dmap"]["distances"]) == 3
    steps = np.array(files["dmap"]["lengths"]) * 0.0165
    np.testing.assert_allclose(files["dmap"]["speeds"], np.array(files["dmap"]["distances"]) / steps, atol=1e-5)
    assert not dmap.Artifacts(trained_cells).eval_path(dmap.Cell("hopper", "dmap", 0.3, 0), 0.3).exists()  # 3 bodies
    assert files["dmap"]["policy_sha256"] == files["dmap-ne"]["policy_sha256"]
    assert files["dmap"]["returns"] != files["dmap-ne"]["returns"]
    assert files["dmap-ne"]["evaluated_at"] == dmap.code_version()   # the code that evaluated it


def test_a_broken_cell_is_named_shown_missing_and_never_retrained(trained_cells, tmp_path):
    root = tmp_path / "cells"
    shutil.copytree(trained_cells, root)
    art = dmap.Artifacts(root)
    dm, orc, rma = (dmap.Cell("hopper", a, 0.3, 0) for a in ("dmap", "oracle", "rma"))
    for name in ("policy.pt", "meta.json"):   # the Oracle's weights, with the meta.json that names them
        shutil.copy(art.dir(orc) / name, art.dir(dm) / name)
    with pytest.raises(dmap.DmapError, match="holds the weights of hopper/oracle/0.3/0, not of hopper/dmap/sigma0.3/seed0"):
        dmap.load_policy(art.dir(dm))
    meta = json.loads((art.dir(rma) / "meta.json").read_text())   # as if its Oracle had been retrained
    (art.dir(rma) / "meta.json").write_text(json.dumps({**meta, "oracle_policy_sha256": "0" * 64}))
    assert "distilled from an Oracle that has since been retrained" in art.problem(rma)
    with pytest.raises(dmap.DmapError, match="retrain it with --force"):
        dmap.train(dmap.TrainConfig.for_cell(rma, "smoke"), root, progress=False, log=lambda *_: None)
    before = {c: (art.dir(c) / "policy.pt").read_bytes() for c in (dm, rma)}
    out = run_cli("reproduce", "--profile", "smoke", "--envs", "hopper", "--archs", "dmap,oracle,rma", "--sigmas", "0.3",
                  "--seeds", "0", "--bodies", "1", "--tables", "tab:iid_performance", "--train", "--artifacts", str(root))
    assert out.returncode == 1 and "Traceback" not in out.stderr and "broken 2 (listed at the end)" in out.stdout
    assert "broken: hopper/dmap/sigma0.3/seed0: " in out.stderr and "2 cells are broken" in out.stderr
    assert "python dmap.py train --env hopper --arch rma --sigma 0.3 --seed 0 --profile smoke --force" in out.stderr
    assert before == {c: (art.dir(c) / "policy.pt").read_bytes() for c in (dm, rma)}      # never retrained
    assert art.results(dm.point, [0], 0.3, 1, "smoke") == {} and art.results(orc.point, [0], 0.3, 1, "smoke")
    # an eval file of another cell, with lists of unequal lengths, or a NaN is evaluated again
    p = art.eval_path(orc, 0.3, 1)
    good = json.loads(p.read_text())
    for bad, why in (({**good, "seed": 1}, "is the eval of hopper/oracle/0.3/1"),
                     ({**good, "returns": good["returns"] * 2}, "lists differ in length"),
                     ({**good, "speeds": [float("nan")]}, "not finite"),
                     ({**good, "testset_sha256": "0" * 64}, "evaluated on another test set")):
        p.write_text(json.dumps(bad))
        assert art.results(orc.point, [0], 0.3, 1, "smoke") == {}
        lines = []
        assert dmap.evaluate_cell(root, orc, [0.3], n_bodies=1, log=lines.append) == [p]
        assert why in lines[0] and "evaluating it again" in lines[0]
        assert json.loads(p.read_text())["returns"] == good["returns"]
    (art.dir(orc) / "config.json").write_text("[1, 2]")
    with pytest.raises(dmap.DmapError, match=r"config.json is corrupt \(a JSON list, not an object\)"):
        art.status(dmap.TrainConfig.for_cell(orc, "smoke"))


def test_read_only_artifacts_print_the_tables_and_evaluate_nothing(trained_cells, monkeypatch):
    lines = []
    monkeypatch.setattr(dmap.os, "access", lambda path, mode: mode != os.W_OK)
    report = dmap.reproduce_grid(trained_cells, ["hopper"], ["oracle"], [0.3], [0], "smoke", n_bodies=2,
                                 tables=["tab:iid_performance"], log=lines.append)
    assert report.before[dmap.Cell("hopper", "oracle", 0.3, 0)] == "trained" and report.todo == []
    assert any("is read-only: 1 trained cells are not evaluated" in line for line in lines)
    assert not dmap.Artifacts(trained_cells).eval_path(dmap.Cell("hopper", "oracle", 0.3, 0), 0.3, 2).exists()


def test_tables_that_cannot_be_written_are_printed_unless_the_user_named_the_directory(tmp_path, capsys):
    tables = {"tab:simple_oracle": dmap.build_table("tab:simple_oracle", dmap.Artifacts(tmp_path), ["hopper"], [0.3],
                                                    [0], "smoke", compare_paper=True)}
    (tmp_path / "a_file").write_text("")
    out = tmp_path / "a_file" / "tables"   # under a file: no directory can be made there
    assert dmap._print_and_write_tables(tables, ["md", "csv"], out, False, True) is not None
    printed = capsys.readouterr().out
    assert "**tab:simple_oracle**" in printed and "paper verdicts: 0 of 0 tested agree; 1 untested" in printed
    with pytest.raises(OSError):
        dmap._print_and_write_tables(tables, ["md"], out, True, True)
    assert dmap._print_and_write_tables(tables, ["md", "csv"], tmp_path / "t", True, True) is None
    assert sorted(p.name for p in (tmp_path / "t").iterdir()) == ["simple_oracle.csv", "simple_oracle.md",
                                                                  "verdicts.csv", "verdicts.md"]


def _stand_in_cell(root, cell, profile="smoke", **overrides):
    """The files of a trained cell (config.json, policy.pt, meta.json) around made-up weights: what
    the tables check before they read its eval files. Returns the policy's checksum."""
    d = dmap.Artifacts(root).dir(cell)
    d.mkdir(parents=True, exist_ok=True)
    cfg = dmap.TrainConfig.for_cell(cell, profile, **overrides).as_dict()
    buffer = io.BytesIO()
    torch.save({"config": cfg, "actor": {}}, buffer)   # no weights: the tables never load them
    policy = buffer.getvalue()
    (d / "policy.pt").write_bytes(policy)
    (d / "config.json").write_text(json.dumps(cfg))
    sha = hashlib.sha256(policy).hexdigest()
    (d / "meta.json").write_text(json.dumps({"profile": profile, "policy_sha256": sha}))
    return sha


def _write_eval(root, cell, test_sigma, profile="smoke", **fields):
    """An eval file of `cell` on test_sigma, of its stand-in policy."""
    sha = _stand_in_cell(root, cell, profile)
    data = {"env": cell.env, "arch": cell.arch, "train_sigma": cell.sigma, "seed": cell.seed, "test_sigma": test_sigma,
            **fields, "testset_sha256": dmap.load_testset(cell.env, test_sigma)[1], "profile": profile,
            "policy_sha256": sha}
    dmap.write_atomic(dmap.Artifacts(root).eval_path(cell, test_sigma),
                      json.dumps({"results_sha256": dmap.results_checksum(data)} | data))


def _fixture_results(root, arch_shifts, seeds=(0, 1), n=100):
    """Eval files where each body has its own difficulty, shared by every arch and seed (and, to
    keep it short, by every test sigma)."""
    rng = np.random.default_rng(0)
    body = rng.normal(1000, 200, n)
    for arch, shift in arch_shifts.items():
        for seed in seeds:
            returns = np.round(body + shift + rng.normal(0, 20, n), 1)
            speeds = np.round(np.full(n, 0.02) if arch == "tcn" else rng.uniform(0.3, 0.6, n), 3)
            for test_sigma in dmap.SIGMAS_TEST:   # every test sigma: the cells count as evaluated
                _write_eval(root, dmap.Cell("hopper", arch, 0.3, seed), test_sigma, returns=returns.tolist(),
                            speeds=speeds.tolist())


EXPECTED_TCN_DMAP = """**tab:tcn_dmap_iid**: IID performance of TCN and DMAP, mean episode reward ± SEM. Profile `smoke` \
(600 env steps and 75 gradient updates per cell, UTD 0.25), 2 seed(s) x 100 test bodies per cell; bold: paired t-test p < 0.001. \
m/s: the median forward speed of the test bodies; †: standing, a median below 0.1 m/s (a return near 900 over 1000 \
steps is a body that stands still).

| σ | Hopper TCN | Hopper DMAP |
|---|---|---|
| σ = 0.3 | 1014 ± 14, 0.02 m/s † | **1028 ± 14, 0.45 m/s** |

Paired t-test over the test bodies, on per-body means over the seeds both arms have:
- Hopper σ = 0.3: DMAP − TCN = +14 per body, p = 1.3e-09 (2 seed(s) paired)
"""


def test_table_from_fixture_files_matches_the_stored_markdown(tmp_path):
    _fixture_results(tmp_path, {"tcn": 0.0, "dmap": 12.0})
    table = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke")
    assert dmap.render_table(table, "md") == EXPECTED_TCN_DMAP
    tex, csv = dmap.render_table(table, "tex"), dmap.render_table(table, "csv")
    assert r"$\sigma$ = 0.3 & $1014 \pm 14$, 0.02\,m/s$^{\dagger}$ & {\boldmath\bfseries $1028 \pm 14$, 0.45\,m/s} \\" in tex
    assert r"\texttt{smoke}" in tex and r"p $<$ 0.001" in tex and "  % Hopper σ = 0.3: DMAP − TCN = +14" in tex
    header, row, tests = list(csv_module.reader(io.StringIO(csv)))
    assert header[:3] == ["σ", "Hopper TCN mean", "Hopper TCN SEM"] and len(row) == len(header)
    values = dict(zip(header, row))
    assert (values["Hopper TCN median speed (m/s)"], values["Hopper DMAP seeds"], values["bold"]) == ("0.020", "2", "Hopper DMAP")
    assert float(values["Hopper DMAP mean"]) == pytest.approx(1028, abs=1)
    assert tests[1] == "Hopper σ = 0.3: DMAP − TCN = +14 per body, p = 1.3e-09 (2 seed(s) paired)"
    _fixture_results(tmp_path, {"tcn": 0.0, "dmap": 2.0})   # a small gap: p > 0.001, no bold
    table = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke")
    res = [dmap.Artifacts(tmp_path).results(dmap.Point("hopper", a, 0.3), [0, 1], 0.3) for a in ("tcn", "dmap")]
    assert dmap.paired_test(*res)[1] > 1e-3 and not any(bold for _, bold in table["rows"][0])
    compared = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke", compare_paper=True)
    assert "(paper 1368 ± 20)" in dmap.cell_text(compared["rows"][0][1][0])   # the paper's Hopper TCN at sigma 0.3


def test_the_typed_in_marks_are_the_papers():
    marks, paper = dmap.paper_marks(), dmap.paper_results()
    assert len(marks) == 4 * 3 * 4
    assert marks["tab:tcn_dmap_iid", "hopper", 0.3] == "tcn" and marks["tab:tcn_dmap_iid", "ant", 0.3] == "dmap"
    assert marks["tab:tcn_dmap_iid", "half_cheetah", 0.3] is None and marks["tab:simple_oracle", "walker", 0.1] == "simple"
    assert [marks["tab:oracle_adapt", e, 0.3] for e in dmap.ENV_NAMES] == [None, "oracle", "oracle", None]
    for (label, e, sigma), mark in marks.items():    # a marked arm has the larger printed mean
        means = {a: paper[e, sigma, sigma, a][0] for a in dmap.PAIR_TABLES[label][0]}
        assert mark is None or means[mark] == max(means.values())


def test_a_body_the_paper_lacks_is_one_record_with_no_paper_marks(tmp_path, monkeypatch):
    """A new body (here a second Hopper) tables, and compares where the paper has marks; the
    marks follow the paper's bodies by name, whatever order ENV keeps."""
    monkeypatch.setattr(dmap, "ENV", {"hopper_b": dmap.ENV["hopper"], **dict(reversed(dmap.ENV.items()))})
    monkeypatch.setattr(dmap, "ENV_NAMES", tuple(dmap.ENV))
    assert dmap.paper_marks()["tab:simple_oracle", "walker", 0.1] == "simple"
    _fixture_results(tmp_path, {"tcn": 0.0, "dmap": 12.0})
    table = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper_b", "hopper"], [0.3], [0, 1],
                             "smoke", compare_paper=True)
    assert [(v["env"], v["paper"], v["ours"]) for v in table["verdicts"]] == [("hopper", "tcn", "dmap")]
    ctx = {"artifacts": dmap.Artifacts(tmp_path), "profile": "smoke", "envs": ["hopper_b", "hopper"], "sigmas": [0.3],
           "seeds": [0, 1], "n_bodies": 100}
    scatter, grid = dmap.fig_paper(ctx).axes
    assert len(grid.get_xticklabels()) == 4 * 3 and "Hopper" in grid.get_xticklabels()[0].get_text()
    # the legend: a colour per arch drawn, a marker per body only where several are drawn, the ±10 % band
    assert [t.get_text() for t in scatter.get_legend().get_texts()] == ["DMAP", "TCN", "±10%"]   # one body drawn


def test_the_scorecard_says_agree_disagree_and_untested(tmp_path):
    _fixture_results(tmp_path, {"tcn": 0.0, "dmap": 12.0, "simple": 0.0, "oracle": 12.0})
    tcn = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper", "ant"], [0.3], [0, 1], "smoke", compare_paper=True)
    simple = dmap.build_table("tab:simple_oracle", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke", compare_paper=True)
    # the paper marks TCN > DMAP on Hopper 0.3: ours DMAP > TCN disagrees; no Ant cells: untested
    assert [v["agreement"] for v in tcn["verdicts"]] == ["disagree", "untested"]
    assert [(v["ours"], v["agreement"]) for v in simple["verdicts"]] == [("oracle", "agree")]   # paper: Oracle
    md = dmap.render_table(tcn, "md")
    assert "- Hopper σ = 0.3: paper TCN > DMAP; ours DMAP > TCN (p = 1.3e-09, 2 seed(s)): disagree" in md
    assert "- Ant σ = 0.3: paper DMAP > TCN; ours untested (no cells): untested" in md
    assert "Within ±10% of the paper's mean: 0 of 2 cells with results." in md
    assert dmap.verdict_summary([tcn, simple]) == "paper verdicts: 1 of 2 tested agree; 1 untested"
    rows = list(csv_module.reader(io.StringIO(dmap.render_table(tcn, "csv"))))
    assert rows[-3][:5] == ["paper verdict", "hopper", "0.3", "tcn", "dmap"] and rows[-3][-1] == "disagree"
    assert rows[-2][-1] == "untested" and rows[-1] == ["within 10% of the paper's mean", "0", "2"]
    assert "  % - Ant σ = 0.3: paper DMAP > TCN; ours untested (no cells): untested" in dmap.render_table(tcn, "tex")
    plain = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke")
    assert "verdicts" not in plain and "paper" not in dmap.render_table(plain, "md")
    # the scorecard: every verdict in one table, by body (Ant before Hopper), the summary under it
    diff = tcn["verdicts"][0]["diff"]
    card = dmap.render_verdicts([simple, tcn], "md")
    # m/s in the difference's order, DMAP's gait beside TCN's standing
    assert (f"| Hopper | 0.3 | tab:tcn_dmap_iid | TCN > DMAP | DMAP > TCN | DMAP − TCN | {diff:+.0f} | 1.3e-09 | 2 "
            "| 0.45 / 0.02 † | disagree | opposite |") in card
    assert "| Ant | 0.3 | tab:tcn_dmap_iid | DMAP > TCN | untested | DMAP − TCN |  |  | 0 |  | untested |  |" in card
    assert "| Hopper | 0.3 | tab:simple_oracle | Oracle > Simple | Oracle > Simple |" in card and "| agree | same |" in card
    assert card.index("| Ant |") < card.index("| Hopper | 0.3 | tab:simple_oracle") < card.index("| Hopper | 0.3 | tab:tcn")
    assert card.endswith("\npaper verdicts: 1 of 2 tested agree; 1 untested\n")
    header, *rows = csv_module.reader(io.StringIO(dmap.render_verdicts([simple, tcn], "csv")))
    assert header == list(dmap.VERDICT_COLUMNS[:-3]) + ["m/s A", "m/s B", "verdict", "direction"] and len(rows) == 3
    assert [r[-1] for r in rows] == ["", "same", "opposite"]   # Ant untested, Hopper simple/oracle, Hopper tcn/dmap
    assert dmap.verdict(("oracle", "rma"), None, -1.0, 0.97, 1)["direction"] is None   # the paper: no winner
    assert float(rows[2][6]) == pytest.approx(diff, abs=0.01) and rows[2][-2] == "disagree" and rows[0][6:8] == ["", ""]
    assert [float(x) for x in rows[2][9:11]] == [pytest.approx(0.45, abs=0.01), 0.02] and rows[0][9:11] == ["", ""]
    out = run_cli("reproduce", "--profile", "smoke", "--envs", "hopper", "--archs", "tcn,dmap", "--sigmas", "0.3",
                  "--seeds", "0-1", "--tables", "tab:tcn_dmap_iid", "--compare-paper", "--format", "md",
                  "--out", str(tmp_path / "t"), "--artifacts", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "t" / "verdicts.md").read_text() in out.stdout and not (tmp_path / "t" / "verdicts.csv").exists()
    # a verdict's speeds are those of the seeds its test pairs, as its difference is: TCN seeds 2-3
    # have no DMAP to pair with, so their gait shows in TCN's table cell only
    for seed in (2, 3):
        _write_eval(tmp_path, dmap.Cell("hopper", "tcn", 0.3, seed), 0.3, returns=[900.0] * 100, speeds=[5.0] * 100)
    four = dmap.build_table("tab:tcn_dmap_iid", dmap.Artifacts(tmp_path), ["hopper"], [0.3], range(4), "smoke",
                            compare_paper=True)
    (v,) = four["verdicts"]
    assert v["n"] == 2 and v["speeds"][0] == pytest.approx(0.02) and four["rows"][0][1][0]["speed"] == pytest.approx(2.51)


def test_only_evals_of_the_policy_now_in_a_cell_and_of_the_profiles_config_count(tmp_path):
    cell, artifacts = dmap.Cell("hopper", "simple", 0.3, 0), dmap.Artifacts(tmp_path)
    _write_eval(tmp_path, cell, 0.3, returns=[900.0] * 100)
    assert artifacts.results(cell.point, [0], 0.3, profile="smoke")
    _stand_in_cell(tmp_path, cell, "smoke", env_steps=1200)   # retrained with an override: its eval is stale
    assert not artifacts.results(cell.point, [0], 0.3) and artifacts.trained(cell) is not None
    _write_eval(tmp_path, cell, 0.3, returns=[900.0] * 100)
    d = artifacts.dir(cell)
    (d / "config.json").write_text(json.dumps(dmap.TrainConfig.for_cell(cell, "smoke", env_steps=1200).as_dict()))
    assert artifacts.results(cell.point, [0], 0.3) and not artifacts.results(cell.point, [0], 0.3, profile="smoke")
    assert artifacts.trained(cell, "smoke") is None   # another budget under the same profile name
    (d / "config.json").write_text(json.dumps(dmap.TrainConfig.for_cell(cell, "smoke").as_dict() | {"precision": "bf16"}))
    assert artifacts.trained(cell, "smoke") is not None   # precision is no budget


def test_bold_goes_to_the_arm_the_paired_test_favours(tmp_path):
    """Simple has seeds 0 and 1 (its mean the higher), Oracle seed 0 only, better than Simple's seed 0."""
    body = np.random.default_rng(0).normal(1000, 200, 100)
    for arch, seed, shift in (("simple", 0, 0.0), ("simple", 1, 200.0), ("oracle", 0, 50.0)):
        _write_eval(tmp_path, dmap.Cell("hopper", arch, 0.3, seed), 0.3, returns=(body + shift).tolist())
    table = dmap.build_table("tab:simple_oracle", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke")
    (_, (simple, simple_bold), (oracle, oracle_bold)), = table["rows"]
    assert simple["mean"] > oracle["mean"] and oracle_bold and not simple_bold
    assert table["tests"] == ["Hopper σ = 0.3: Oracle − Simple = +50 per body, p = 0 (1 seed(s) paired)"]
    one = dmap._cell({0: np.array([900.0])}, 1)
    assert dmap.cell_text(one) == "900 ± —, speed —" and dmap.cell_text(one, "tex") == r"$900 \pm \text{---}$, speed ---"


def test_paper_values_are_typed_in_for_every_cell():
    paper = dmap.paper_results()
    assert len(paper) == 4 * 3 * 4 * 6
    assert paper["hopper", 0.3, 0.3, "tcn"] == (1368.0, 20.0) and paper["ant", 0.1, 0.1, "dmap"] == (2240.0, 11.0)


def _tables(root):
    return {p.name: p.read_text() for p in sorted((root / "tables").iterdir())}


TINY = ["reproduce", "--profile", "smoke", "--envs", "hopper", "--archs", "simple,oracle", "--sigmas", "0.3",
        "--seeds", "0-1", "--bodies", "3", "--tables", "tab:simple_oracle,tab:iid_performance", "--train"]


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory):
    """The TINY grid trained and tabled once by one local driver: (its root, its output, its tables),
    the reference of every other way to fill it. Tests copy the root before they change it."""
    root = tmp_path_factory.mktemp("tiny")
    first = run_cli(*TINY, "--artifacts", str(root))
    assert first.returncode == 0, first.stderr
    return root, first, _tables(root)


def test_reproduce_tiny_grid_trains_caches_and_reevaluates(tmp_path, tiny_grid):
    grid = TINY[:-1]
    root, first, tables = tiny_grid
    shutil.copytree(root, tmp_path / "a")
    assert "missing 4" in first.stdout and first.stdout.count(": done") == 4 and "± " in first.stdout
    second = run_cli(*grid, "--train", "--artifacts", str(tmp_path / "a"))
    assert "evaluated 4" in second.stdout and ": done" not in second.stdout
    assert _tables(tmp_path / "a") == tables and second.stdout.split("\n", 1)[1].replace(
        str(tmp_path / "a"), str(root)) == first.stdout.split("\n", 1)[1].split("[4/4]")[1].split("\n", 1)[1]
    one = dmap.Artifacts(tmp_path / "a").eval_path(dmap.Cell("hopper", "oracle", 0.3, 1), 0.7, 3)
    stored = one.read_text()
    one.unlink()
    third = run_cli(*grid, "--artifacts", str(tmp_path / "a"))
    assert "trained but not evaluated 1" in third.stdout and "[1/1] hopper/oracle/sigma0.3/seed1: done" in third.stdout
    assert one.read_text() == stored and _tables(tmp_path / "a") == tables
    parallel = run_cli(*grid, "--train", "--jobs", "2", "--artifacts", str(tmp_path / "b"))
    assert parallel.returncode == 0, parallel.stderr
    assert _tables(tmp_path / "b") == tables


def test_the_cpu_estimate_counts_each_untrained_dependency_once():
    cell = functools.partial(dmap.Cell, "hopper", sigma=0.3, seed=0)
    est = functools.partial(dmap.estimate_cpu_s, profile="medium")
    eval_s = est([cell("simple")]) - dmap._train_cpu_s(cell("simple"), "medium")
    assert eval_s > 0
    oracle, rma = dmap._train_cpu_s(cell("oracle"), "medium"), dmap._train_cpu_s(cell("rma"), "medium")
    assert 0 < rma < oracle
    assert est([cell("rma")]) == pytest.approx(eval_s + oracle + rma)            # its Oracle too
    assert est([cell("oracle"), cell("rma")]) == pytest.approx(2 * eval_s + oracle + rma)   # once
    assert est([cell("rma")], trained=lambda c: c.arch == "oracle") == pytest.approx(eval_s + rma)
    dmap_s = dmap._train_cpu_s(cell("dmap"), "medium")
    assert est([cell("dmap"), cell("dmap-ne")]) == pytest.approx(2 * eval_s + dmap_s)
    assert est([cell("dmap-ne")], trained=lambda c: True) == pytest.approx(eval_s)
    measured = {("hopper", "dmap"): 1234.0}                  # a trained cell's wall time prices its kind
    assert est([cell("dmap")], measured=measured) == pytest.approx(eval_s + 1234.0)


def test_measured_wall_times_price_the_missing_cells(tmp_path):
    for seed, wall_s in ((0, 100.0), (1, 300.0), (2, 200.0)):
        _stand_in_cell(tmp_path, dmap.Cell("hopper", "simple", 0.3, seed), "smoke")
        meta = tmp_path / "hopper" / "simple" / "sigma0.3" / f"seed{seed}" / "meta.json"
        meta.write_text(json.dumps(json.loads(meta.read_text()) | {"wall_s": wall_s}))
    assert dmap.measured_train_s(dmap.Artifacts(tmp_path), "smoke") == {("hopper", "simple"): 200.0}
    assert dmap.measured_train_s(dmap.Artifacts(tmp_path), "medium") == {}
    # a kind with no trained cell is priced from a stopped run's own pace (10 ms a step) over the budget
    cell = dmap.Cell("hopper", "dmap", 0.3, 0)
    d = dmap.Artifacts(tmp_path).dir(cell)
    d.mkdir(parents=True)
    (d / "curve.csv").write_text(",".join(dmap.CURVE_COLUMNS) + "\n200000,2000,50000,200,500,0.3,0.1,1,-5"
                                 "\n400000,4000,100000,400,500,0.3,0.1,1,-5\n")
    torch.save({"config": dmap.TrainConfig.for_cell(cell, "medium").as_dict(), "run": {"step": 400_000}},
               d / "checkpoint.pt")
    assert dmap.measured_train_s(dmap.Artifacts(tmp_path), "medium") == {("hopper", "dmap"): pytest.approx(10_000)}
    assert dmap.measured_train_s(dmap.Artifacts(tmp_path), "smoke") == {("hopper", "simple"): 200.0}   # not its profile
    # a cell trained in the precision this machine does not default to: scaled by the model's ratio
    tcn, other = dmap.Cell("hopper", "tcn", 0.3, 0), "fp32" if dmap.default_precision("tcn") == "bf16" else "bf16"
    _stand_in_cell(tmp_path, tcn, "smoke", precision=other)
    meta = dmap.Artifacts(tmp_path).dir(tcn) / "meta.json"
    meta.write_text(json.dumps(json.loads(meta.read_text()) | {"wall_s": 1000.0}))
    ratio = dmap._sac_model_s(tcn, "smoke", dmap.default_precision("tcn")) / dmap._sac_model_s(tcn, "smoke", other)
    assert ratio != pytest.approx(1.0)
    assert dmap.measured_train_s(dmap.Artifacts(tmp_path), "smoke")[("hopper", "tcn")] == pytest.approx(1000.0 * ratio)
    # a run that switched to the default precision at step 600 (wall clock 300 s of its 1000, read
    # off its curve between rows): only the first 300 s are scaled; dmap-ne (its eval files only) is no kind
    (meta.parent / "curve.csv").write_text(",".join(dmap.CURVE_COLUMNS) + "\n400,200,100,4,5,0,1,1,-5"
                                           "\n800,400,200,8,5,0,1,1,-5\n1000,1000,250,10,5,0,1,1,-5\n")
    meta.write_text(json.dumps(json.loads(meta.read_text()) | {"env_steps": 1000, "how_it_ran": [
        {"from_env_step": 0, "precision": other, "conv": "banded"},
        {"from_env_step": 600, "precision": dmap.default_precision("tcn"), "conv": "banded"}]}))
    assert dmap.wall_s_per_precision(meta.parent, json.loads(meta.read_text()), other) == {
        other: pytest.approx(300.0), dmap.default_precision("tcn"): pytest.approx(700.0)}
    _stand_in_cell(tmp_path, dmap.Cell("hopper", "dmap", 0.3, 1), "smoke")
    meta = dmap.Artifacts(tmp_path).dir(dmap.Cell("hopper", "dmap", 0.3, 1)) / "meta.json"
    meta.write_text(json.dumps(json.loads(meta.read_text()) | {"wall_s": 500.0}))
    dmap.Artifacts(tmp_path).dir(dmap.Cell("hopper", "dmap-ne", 0.3, 1)).mkdir(parents=True)   # reads dmap's meta
    assert dmap.measured_train_s(dmap.Artifacts(tmp_path), "smoke") == {
        ("hopper", "simple"): 200.0, ("hopper", "tcn"): pytest.approx(300.0 * ratio + 700.0), ("hopper", "dmap"): 500.0}


def test_a_stopped_run_is_priced_for_what_it_has_left_at_its_own_pace(tmp_path):
    """A checkpoint beside a curve at 400 k of the 1 M medium steps, 10 ms a step since its updates
    began: 600 k steps are left, 6000 s at that pace; under another profile, whose `train` refuses
    that checkpoint, all of the cell, and reproduce says why."""
    cell = dmap.Cell("hopper", "simple", 0.3, 0)
    artifacts, d = dmap.Artifacts(tmp_path), dmap.Artifacts(tmp_path).dir(cell)
    d.mkdir(parents=True)
    rows = [[step, step / 100, step // 4, step // 1000, 500.0, 0.3, 0.1, 1.0, -5.0] for step in (200_000, 400_000)]
    rows.insert(0, [5000, 1.0, 0, 5, 10.0, 0.0, 1.0, "nan", "nan"])   # before learning_starts: steps only

    def write_curve(rows):
        (d / "curve.csv").write_text("\n".join([",".join(dmap.CURVE_COLUMNS)] + [",".join(map(str, r)) for r in rows]))
    write_curve(rows)
    assert dmap.stopped_run(artifacts, cell, "medium")[0] == 0.0          # no checkpoint: nothing resumes
    (d / "checkpoint.pt").write_bytes(b"a stand-in that is no checkpoint")
    assert dmap.stopped_run(artifacts, cell, "medium")[0] == 0.0          # train would refuse it too
    assert "corrupt or truncated" in dmap.stopped_run(artifacts, cell, "medium")[1]
    # what status() reads of a checkpoint: its config and its step
    torch.save({"config": dmap.TrainConfig.for_cell(cell, "medium").as_dict(), "run": {"step": 400_000}},
               d / "checkpoint.pt")
    assert dmap.stopped_run(artifacts, cell, "medium") == (pytest.approx(0.4), None)
    assert dmap.left_to_train_s(artifacts, cell, "medium") == pytest.approx(600_000 * 0.01)
    eval_s = dmap.estimate_cpu_s([cell], "medium") - dmap._train_cpu_s(cell, "medium")
    left = functools.partial(dmap.left_to_train_s, artifacts, profile="medium")
    assert dmap.estimate_cpu_s([cell], "medium", left=left) == pytest.approx(eval_s + 6000)
    # a warm start's refill (the updates counter standing still) and a wall clock that went back
    # (a spliced curve) are left out of the pace
    write_curve(rows[:2] + [[210_000, 2010, 50_000, 210, 0, 0, 0, 1, -5], [220_000, 1900, 52_500, 220, 0, 0, 0, 1, -5],
                            [400_000, 3700, 97_500, 400, 0, 0, 0, 1, -5]])
    assert dmap.own_pace_left_s(d, 1_000_000) == pytest.approx(600_000 * 1800 / 180_000)
    write_curve(rows[:2])   # cut at 200 k, one row with updates gives no pace: the model, for the 80 % left
    assert dmap.left_to_train_s(artifacts, cell, "medium") == pytest.approx(0.8 * dmap._train_cpu_s(cell, "medium"))
    write_curve(rows)
    args = ("reproduce", "--envs", "hopper", "--archs", "simple", "--sigmas", "0.3", "--seeds", "0",
            "--tables", "tab:simple_oracle", "--out", str(tmp_path / "t"), "--artifacts", str(tmp_path))
    out = run_cli(*args)
    assert out.returncode == 0, out.stderr
    assert "hopper/simple/sigma0.3/seed0 resumes from its checkpoint; its curve: 400,000 of 1,000,000 env steps" \
        in out.stdout and "; about 1.7 h of a core left" in out.stdout
    with artifacts.lock(cell, log=lambda *_: None):   # a trainer in another process holds it
        out = run_cli(*args)
    assert out.returncode == 0, out.stderr
    assert "hopper/simple/sigma0.3/seed0 is training now (another process: --train waits for it); its curve: " \
        "400,000 of 1,000,000" in out.stdout
    share, why = dmap.stopped_run(artifacts, cell, "paper")   # medium's UTD 0.25 is not paper's 0.1
    assert share == 0.0 and "another config" in why and "utd" in why
    out = run_cli(*args, "--profile", "paper")
    assert out.returncode == 0, out.stderr
    assert "resumes from its checkpoint" not in out.stdout
    assert "hopper/simple/sigma0.3/seed0 is priced from scratch: " in out.stdout and "another config" in out.stdout


def test_a_stopped_run_that_switched_precision_is_paced_since_the_switch(tmp_path):
    """10 ms a step to 400 k, 5 ms after `train --precision` switched it there: what is left goes
    at 5 ms; a run that never switched (or whose first segment predates the keys) at the mean."""
    cell = dmap.Cell("hopper", "dmap", 0.3, 0)
    d = dmap.Artifacts(tmp_path).dir(cell)
    d.mkdir(parents=True)
    rows = [[200_000, 2000, 50_000], [400_000, 4000, 100_000], [600_000, 5000, 150_000]]
    (d / "curve.csv").write_text("\n".join([",".join(dmap.CURVE_COLUMNS)] + [
        ",".join(map(str, r + [r[0] // 1000, 500, 0.3, 0.1, 1, -5])) for r in rows]))

    def checkpoint(*segments):
        torch.save({"config": dmap.TrainConfig.for_cell(cell, "medium").as_dict(),
                    "run": {"step": 600_000, "code": [{"env_step": step, **how} for step, how in segments]}},
                   d / "checkpoint.pt")
    fp32, bf16 = {"precision": "fp32", "conv": "banded"}, {"precision": "bf16", "conv": "banded"}
    checkpoint((0, fp32), (400_000, bf16))
    assert dmap.last_switch_step(d) == 400_000
    assert dmap.own_pace_left_s(d, 1_000_000) == pytest.approx(400_000 * 0.005)
    for segments in (((0, bf16), (400_000, bf16)), ((0, {}), (400_000, bf16))):
        checkpoint(*segments)
        assert dmap.last_switch_step(d) == 0
        assert dmap.own_pace_left_s(d, 1_000_000) == pytest.approx(400_000 * 3000 / 400_000)
    # the same rule writes meta.json's how_it_ran: a segment without the keys is no switch there either
    assert dmap.how_switches([{"env_step": 0}, {"env_step": 400_000, **bf16}]) == [{"from_env_step": 0}]
    assert dmap.how_switches([{"env_step": 0, **fp32}, {"env_step": 400_000, **bf16}]) == [
        {"from_env_step": 0, **fp32}, {"from_env_step": 400_000, **bf16}]
    checkpoint((0, fp32), (600_000, bf16))   # switched, no stretch since: the pace so far
    assert dmap.own_pace_left_s(d, 1_000_000) == pytest.approx(400_000 * 3000 / 400_000)


def test_a_stopped_run_is_priced_as_it_goes_on_with_the_precision_it_started_with(tmp_path):
    """A run begun on a CPU with other defaults (precision: native bf16 or not) goes on as it ran
    (config_to_train), so reproduce prices what it has left, not the whole cell."""
    cell, artifacts = dmap.Cell("hopper", "dmap", 0.3, 0), dmap.Artifacts(tmp_path)
    other = "fp32" if dmap.default_precision("dmap") == "bf16" else "bf16"
    d = artifacts.dir(cell)
    d.mkdir(parents=True)
    (d / "curve.csv").write_text(",".join(dmap.CURVE_COLUMNS) + "\n400000,7200,100000,400,500,0.3,0.1,1,-5\n")
    torch.save({"config": dmap.TrainConfig.for_cell(cell, "medium", precision=other).as_dict(), "run": {"step": 400_000}},
               d / "warmstart.pt")
    assert dmap.stopped_run(artifacts, cell, "medium") == (pytest.approx(0.4), None)


def test_cells_say_how_each_cell_was_made_how_far_a_run_got_and_where_it_is_evaluated(tmp_path, tiny_grid):
    shutil.copytree(tiny_grid[0], tmp_path, dirs_exist_ok=True)
    artifacts = dmap.Artifacts(tmp_path)
    stopped, running, unreadable, rma = (dmap.Cell("hopper", "simple", 0.3, 5), dmap.Cell("hopper", "simple", 0.3, 6),
                                         dmap.Cell("hopper", "simple", 0.3, 7), dmap.Cell("hopper", "rma", 0.3, 0))
    curves = {stopped: ",".join(dmap.CURVE_COLUMNS) + "\n200000,3600,50000,200,400,0.2,0.1,1,-5"
                       "\n400000,7200,100000,400,500,0.3,0.1,1,-5\n",
              running: ",".join(dmap.CURVE_COLUMNS) + "\n400000,7200,100000,400,500,0.3,0.1,1,-5\n",
              unreadable: "not a curve", rma: "round,env_step,samples,student_return,regression_loss\n2,5000,9000,300,0.1\n"}
    for cell, curve in curves.items():   # a run's curve beside its checkpoint
        d = artifacts.dir(cell)
        d.mkdir(parents=True)
        (d / "curve.csv").write_text(curve)
        (d / "checkpoint.pt").write_bytes(b"a stand-in: only its presence is read")
    # a readable checkpoint (its config, as status reads it) at medium's 1 M steps: 18 ms a step
    torch.save({"config": dmap.TrainConfig.for_cell(stopped, "medium").as_dict(), "run": {"step": 400_000}},
               artifacts.dir(stopped) / "checkpoint.pt")
    broken = artifacts.dir(dmap.Cell("hopper", "oracle", 0.3, 1))
    (broken / "policy.pt").write_bytes(b"not the policy meta.json names")
    (tmp_path / "hopper" / "simple" / "sigma0.3" / "seed0_old").mkdir()
    lost = dmap.Cell("hopper", "tcn", 0.3, 0)   # its checkpoint did not travel with the curve
    artifacts.dir(lost).mkdir(parents=True)
    (artifacts.dir(lost) / "curve.csv").write_text(curves[stopped])
    with artifacts.lock(running, log=lambda *_: None):
        rows = {r["cell"]: r for r in dmap.cell_rows(artifacts)}
    assert not artifacts.training_now(running)   # the lock went with its holder
    meta = json.loads((artifacts.dir(dmap.Cell("hopper", "simple", 0.3, 0)) / "meta.json").read_text())
    assert rows["hopper/simple/sigma0.3/seed0"] | {"cpu": None} == {
        "cell": "hopper/simple/sigma0.3/seed0", "state": "trained", "profile": "smoke", "env_steps": meta["env_steps"],
        "updates": meta["updates"], "wall_s": meta["wall_s"], "cpu": None, "precision": "fp32", "conv": None,
        "evaluated": "ours (3 bodies): 0.1, 0.3, 0.5, 0.7"}
    assert rows["hopper/simple/sigma0.3/seed0"]["cpu"] == "{cpu_model}, {torch_cpu_capability}".format(**dmap.machine())
    assert rows[stopped.label]["state"] == ("stopped: 400,000 env steps in its curve, about 3.0 h of a core left "
                                            "at its pace; its train command resumes it")
    assert rows[stopped.label]["profile"] == "medium"
    assert rows[running.label]["state"] == "training now: 400,000 env steps in its curve"
    assert (rows[running.label]["env_steps"], rows[running.label]["updates"], rows[running.label]["wall_s"]) == (
        400000, 100000, 7200)
    assert rows[unreadable.label]["state"] == "stopped: its curve unreadable or not begun; its train command resumes it"
    assert rows[rma.label]["state"] == "stopped: RMA phase 2 round 3; its train command resumes it"
    assert rows[lost.label]["state"] == "not trained: a curve without its checkpoint.pt; its train command starts over"
    assert rows[lost.label]["env_steps"] is None
    assert rows["hopper/oracle/sigma0.3/seed1"]["state"].startswith("broken: ") and "policy.pt" in rows[
        "hopper/oracle/sigma0.3/seed1"]["state"]
    assert rows["hopper/simple/sigma0.3/seed0_old"]["state"].startswith("broken: ") and "not a cell directory" in rows[
        "hopper/simple/sigma0.3/seed0_old"]["state"]
    out = run_here("cells", "--artifacts", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert f"| hopper/simple/sigma0.3/seed0 | trained | smoke | {meta['env_steps']:,} / {meta['updates']:,} | " in out.stdout
    parsed = list(csv_module.DictReader(io.StringIO(run_here("cells", "--format", "csv", "--artifacts",
                                                             str(tmp_path)).stdout)))
    assert tuple(parsed[0]) == dmap.CELL_COLUMNS and len(parsed) == len(rows)
    assert next(r for r in parsed if r["cell"] == stopped.label)["wall_s"] == "7200.0"


def test_the_grid_runs_what_is_left_to_train_longest_first(tmp_path):
    """A trained cell only evaluates, so it goes after the ones still to train, whatever its arch;
    a measured wall time orders its kind; RMA and DMAP-ne wait for the cells they read."""
    cell = functools.partial(dmap.Cell, "hopper", sigma=0.3, seed=0)
    _stand_in_cell(tmp_path, cell("dmap"), "smoke")
    artifacts = dmap.Artifacts(tmp_path)
    first, second = dmap.grid_waves(artifacts, [cell("simple"), cell("dmap"), cell("tcn"), cell("rma")], "smoke",
                                    3, train_missing=True)
    assert first == [cell("tcn"), cell("simple"), cell("dmap")] and second == [cell("rma")]
    meta = tmp_path / "hopper" / "dmap" / "sigma0.3" / "seed0" / "meta.json"
    meta.write_text(json.dumps(json.loads(meta.read_text()) | {"wall_s": 1e6}))   # dmap cells take long here
    cells = [cell("simple"), cell("dmap", seed=1), cell("tcn")]
    assert dmap.grid_waves(artifacts, cells, "smoke", 3, train_missing=True)[0][0] == cell("dmap", seed=1)
    assert dmap.grid_waves(artifacts, cells, "smoke", 3, train_missing=False)[0] == cells   # eval only: as given


def test_reproduce_bad_input_is_one_clear_line(tmp_path):
    for args, message in ((["--tables", "tab:nope"], "unknown table"), (["--format", "xls"], "unknown format"),
                          (["--envs", ","], "empty list"), (["--jobs", "0"], "jobs")):
        out = run_here("reproduce", *args, "--artifacts", str(tmp_path))
        assert out.returncode != 0 and message in out.stderr and len(out.stderr.strip().splitlines()) == 1
    _fixture_results(tmp_path, {"simple": 0.0}, seeds=(0,))
    path = dmap.Artifacts(tmp_path).eval_path(dmap.Cell("hopper", "simple", 0.3, 0), 0.3)
    path.write_text(path.read_text().replace('"testset_sha256": "', '"testset_sha256": "0'))
    cell = dmap.Cell("hopper", "simple", 0.3, 0)
    with pytest.raises(dmap.DmapError, match="evaluated on another test set"):
        dmap.load_eval(path, cell, 0.3)
    assert dmap.Artifacts(tmp_path).state(cell, "smoke", 100) == "trained"   # reproduce evaluates it again


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_stops_the_whole_grid_and_a_rerun_resumes(tmp_path, signum):
    """Ctrl-C reaches the whole process group; SIGTERM only the driver, which passes it on."""
    args = [sys.executable, dmap.__file__, *TINY[:-1], "--archs", "simple,tcn", "--jobs", "2", "--train",
            "--artifacts", str(tmp_path)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while not list(tmp_path.glob("hopper/*/sigma0.3/seed*/.lock")) and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    if signum == signal.SIGINT:
        os.killpg(p.pid, signum)
    else:
        p.send_signal(signum)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 128 + signum, (stdout, stderr)
    assert "grid stopped by signal" in stderr and "rerun the same command to resume" in stderr
    assert "Traceback" not in stderr + stdout
    time.sleep(0.5)
    assert _process_group(p.pid) == []                               # no worker left behind
    rerun = run_cli(*TINY[:-1], "--archs", "simple,tcn", "--jobs", "2", "--train", "--artifacts", str(tmp_path))
    assert rerun.returncode == 0, rerun.stderr
    assert len(list(tmp_path.glob("hopper/*/sigma0.3/seed*/meta.json"))) == 4   # 2 ran, 2 queued


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_stops_eval_jobs_with_no_worker_left(tmp_path, signum):
    """Ant episodes run their 1000 steps, so a 2-worker eval is still busy when the signal comes."""
    cfg = dmap.TrainConfig.for_cell(dmap.Cell("ant", "simple", 0.1, 0), "smoke")
    dmap.train(cfg, tmp_path, progress=False, log=lambda *_: None)
    args = [sys.executable, dmap.__file__, "eval", "--env", "ant", "--arch", "simple", "--sigma", "0.1",
            "--test-sigma", "0.1", "--jobs", "2", "--artifacts", str(tmp_path)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 60
    while len(_process_group(p.pid)) < 3 and time.time() < deadline:   # the driver and its 2 workers
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(p.pid, signum) if signum == signal.SIGINT else p.send_signal(signum)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 128 + signum, (stdout, stderr)
    assert "stopped by signal" in stderr and "Traceback" not in stderr + stdout
    time.sleep(0.5)
    assert _process_group(p.pid) == []
    assert not dmap.Artifacts(tmp_path).eval_path(dmap.Cell("ant", "simple", 0.1, 0), 0.1).exists()


def _half_second_cell(task):
    time.sleep(0.5)


def test_a_stop_starts_no_queued_cell(monkeypatch):
    """Only `jobs` cells are ever in flight: once a signal is seen, the queue is dropped."""
    monkeypatch.setattr(dmap, "_fill_cell_task", _half_second_cell)
    stop = {"signal": None, "workers": []}
    seen = []
    for task, outcome in dmap._local_map(list(range(8)), 2, stop):
        seen.append(task)
        stop["signal"] = signal.SIGINT            # as the driver's handler would
    assert len(seen) == 2 and stop["workers"] == []


def test_cells_fork_only_while_the_heartbeat_is_not_printing(monkeypatch):
    """A fork while the heartbeat thread holds stdout's lock could hang the child: _local_map
    forks its pool only while holding the heartbeat's lock."""
    monkeypatch.setattr(dmap, "_fill_cell_task", _half_second_cell)
    busy = threading.Lock()
    busy.acquire()                                 # the heartbeat is printing
    threading.Timer(1.0, busy.release).start()
    start = time.monotonic()
    stop = {"signal": None, "workers": []}
    assert len(list(dmap._local_map(list(range(2)), 2, stop, busy))) == 2
    assert time.monotonic() - start >= 1.5        # waited for the lock, then 0.5 s of cells


def test_a_grid_logs_the_cells_being_trained(tmp_path):
    """The heartbeat names each cell whose curve grew since its last line, with the curve's last row."""
    growing, idle = dmap.Cell("hopper", "dmap", 0.3, 0), dmap.Cell("hopper", "rma", 0.3, 0)
    dmap.write_atomic(dmap.Artifacts(tmp_path).dir(idle) / "curve.csv",   # written before the grid began
                      "round,env_step,samples,student_return,regression_loss\n3,9,1200,610.3,0.01\n")
    lines = []
    with dmap._heartbeat(dmap.Artifacts(tmp_path), [growing, idle, dmap.Cell("hopper", "tcn", 0.3, 0)], "medium", lines.append, 0.1):
        time.sleep(0.05)
        dmap.write_atomic(dmap.Artifacts(tmp_path).dir(growing) / "curve.csv",
                          "env_step,wall_s,updates,episodes,train_return,train_speed\n10000,720,2500,40,871.6,0.35\n")
        time.sleep(0.3)
    assert lines and set(lines) == {"  hopper/dmap/sigma0.3/seed0: 10,000 of 1,000,000 env steps, 2,500 updates, "
                                    "0.2 h; training return 872, 0.35 m/s"}
    rma = dmap.TrainConfig.for_cell(idle, "medium")
    assert dmap.training_progress(dmap.Artifacts(tmp_path).dir(idle), rma) == \
        f"RMA phase 2 round 4 of {rma.rma_rounds}, 1,200 samples, student return 610"


def test_ray_executor_gives_the_local_cells_and_a_rerun_trains_its_failed_one(tmp_path, tiny_grid):
    pytest.importorskip("ray")
    seed0 = [*TINY[:TINY.index("--seeds")], "--seeds", "0", *TINY[TINY.index("--seeds") + 2:]]   # 2 of its 4 cells
    broken = dmap.Artifacts(tmp_path).dir(dmap.Cell("hopper", "oracle", 0.3, 0)) / "checkpoint.pt"
    broken.parent.mkdir(parents=True)
    broken.write_bytes(b"PK\x03\x04 truncated")                      # this cell fails: a corrupt checkpoint
    first = run_cli(*seed0, "--executor", "ray", "--address", "local", "--artifacts", str(tmp_path))
    assert first.returncode != 0 and "hopper/oracle/sigma0.3/seed0: FAILED" in first.stdout
    assert first.stdout.count(": done") == 1 and "1 of 2 cells failed" in first.stderr
    broken.unlink()
    second = run_cli(*seed0, "--artifacts", str(tmp_path))   # the rerun's rule is the executors' own
    assert second.returncode == 0, second.stderr
    assert "missing 1 " in second.stdout and "[1/1] hopper/oracle/sigma0.3/seed0: done" in second.stdout
    for arch in ("simple", "oracle"):   # the same weights and per-body results as the local driver's
        cell = dmap.Cell("hopper", arch, 0.3, 0)
        ours, local = dmap.Artifacts(tmp_path), dmap.Artifacts(tiny_grid[0])
        assert ours.intact(cell)[0]["policy_sha256"] == local.intact(cell)[0]["policy_sha256"]
        assert ours.results(cell.point, [0], 0.7, 3)[0].tolist() == local.results(cell.point, [0], 0.7, 3)[0].tolist()

def test_ctrl_c_stops_a_ray_grid_and_its_running_cell_checkpoints(tmp_path):
    """ray.cancel reaches a running cell as a SIGINT would: it checkpoints; queued cells never start.
    The quick profile: a smoke cell can finish its 600 steps between its first curve row and the
    cancel (CI saw 0 cells stopped), a quick one is minutes from done."""
    pytest.importorskip("ray")
    args = [sys.executable, dmap.__file__, *TINY[:-1], "--profile", "quick", "--archs", "simple,oracle,tcn", "--train",
            "--executor", "ray", "--address", "local", "--artifacts", str(tmp_path)]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    # a curve row: a cell is in its training loop (a Ctrl-C during its setup has nothing to save)
    while not list(tmp_path.glob("hopper/*/sigma0.3/seed*/curve.csv")) and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=150)
    assert p.returncode == 130 and "grid stopped by signal 2" in stderr, (stdout, stderr)
    assert "Traceback" not in stderr + stdout
    stopped = re.search(r"(\d+) stopped mid-cell \(([^;]*);", stderr)
    # Ray's cancel calls _thread.interrupt_main(), which runs the cell's Python SIGINT handler
    assert int(stopped[1]) >= 1 and int(stopped[1]) == len(list(tmp_path.glob("hopper/*/sigma0.3/seed*/checkpoint.pt")))
    time.sleep(0.5)
    assert _process_group(p.pid) == []


def test_a_waiter_whose_lock_file_was_removed_takes_the_lock_anew(tmp_path):
    """A run refused before it began removes its .lock; one that waited on it must not hold a lock
    on the removed file (a third run would then train the cell beside it)."""
    import fcntl
    import threading
    cell, artifacts = dmap.Cell("hopper", "simple", 0.3, 0), dmap.Artifacts(tmp_path)
    holding, release = threading.Event(), threading.Event()

    def waiter():
        with artifacts.lock(cell, log=lambda *_: None):
            holding.set()
            release.wait(30)
    with artifacts.lock(cell, log=lambda *_: None):   # created the directories: removes them on the way out
        thread = threading.Thread(target=waiter)
        thread.start()
        time.sleep(0.3)
    assert holding.wait(30)
    with open(artifacts.dir(cell) / ".lock", "w") as third, pytest.raises(BlockingIOError):
        fcntl.flock(third, fcntl.LOCK_EX | fcntl.LOCK_NB)
    release.set()
    thread.join()
    d = artifacts.dir(cell)   # a trainer killed while writing its checkpoint left its temp file
    (d / ".checkpoint.pt.x1.tmp").write_bytes(b"half")
    (d / ".eval_sigma0.3.json.x2.tmp").write_text("{")   # an eval's, maybe still being written
    with artifacts.lock(cell, log=lambda *_: None):
        assert sorted(p.name for p in d.iterdir()) == [".eval_sigma0.3.json.x2.tmp", ".lock"]


def test_two_drivers_on_one_artifacts_directory(tmp_path, tiny_grid):
    procs = [subprocess.Popen([sys.executable, dmap.__file__, *TINY, "--artifacts", str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    for arch in ("simple", "oracle"):
        for seed in (0, 1):
            d = dmap.Artifacts(tmp_path).dir(dmap.Cell("hopper", arch, 0.3, seed))
            dmap.load_policy(d)
            steps = [r.split(",")[0] for r in (d / "curve.csv").read_text().splitlines()[1:]]
            assert steps == [str(s) for s in range(100, 601, 100)]
    assert _tables(tmp_path) == tiny_grid[2]   # what one driver alone makes


# ---------------------------------------------------------------------------------------------
# 11-15. The authors' release, tables, figures, benchmarks and the command line
# ---------------------------------------------------------------------------------------------

def test_help_lists_every_command_with_an_example():
    out = run_cli("--help")
    assert out.returncode == 0
    commands = [c for c in dmap.cli.commands]
    for c in commands:
        assert c in out.stdout
        sub = run_here(c, "--help")
        assert sub.returncode == 0 and "Example: python dmap.py" in sub.stdout


def test_reproduce_without_results_marks_every_cell_missing(tmp_path):
    out = run_cli("reproduce", "--artifacts", str(tmp_path), "--envs", "hopper,ant", "--seeds", "0-1")
    assert out.returncode == 0, out.stderr
    assert "missing 72 " in out.stdout and "—" in out.stdout and "reproduce --train" in out.stdout
    assert not re.search(r"\d ± \d", out.stdout)  # no number anywhere: nothing was trained
    for label in dmap.TABLES:
        assert f"**{label}**" in out.stdout
        for fmt in dmap.FORMATS:
            assert (tmp_path / "tables" / f"{label.split(':')[1]}.{fmt}").stat().st_size > 0
    one = run_cli("reproduce", "--artifacts", str(tmp_path), "--envs", "hopper", "--sigmas", "0.3", "--out",
                  str(tmp_path / "one"))   # one train σ: the other σ's OOD tables would be all —
    assert one.returncode == 0, one.stderr
    assert "**tab:ood_sigma_03**" in one.stdout and "**tab:ood_sigma_01**" not in one.stdout
    assert sorted(p.stem for p in (tmp_path / "one").glob("*.md")) == sorted(
        label.split(":")[1] for label in dmap.TABLES if label not in ("tab:ood_sigma_01", "tab:ood_sigma_05"))


def test_cli_bad_input_is_one_line_without_traceback(tmp_path):
    for i, args in enumerate((["reproduce", "--envs", "mouse"], ["reproduce", "--format", "xls"],
                              ["reproduce", "--sigmas", "0.2"], ["reproduce", "--address", "auto"], ["testsets"])):
        run = run_cli if i == 0 else run_here   # the first in a fresh process: the real entry point
        out = run(*args, "--artifacts", str(tmp_path)) if args[0] == "reproduce" else run(*args)
        assert out.returncode != 0 and "Traceback" not in out.stderr
        assert out.stderr.strip().startswith("Error:") and len(out.stderr.strip().splitlines()) == 1


def test_an_os_error_is_one_line_whose_hint_fits_its_cause(tmp_path):
    from click.testing import CliRunner
    group = dmap.Cli()

    @group.command()
    @click.argument("kind")
    def fail(kind):
        raise PermissionError(13, "Permission denied", "/ro/x") if kind == "perm" else \
            FileNotFoundError(2, "No such file or directory", "/a/meta.json")
    perm, gone = (CliRunner().invoke(group, ["fail", k]) for k in ("perm", "gone"))
    assert perm.exit_code == gone.exit_code == 1
    assert "/ro/x: Permission denied (check that the directory is writable" in perm.output
    assert "/a/meta.json: No such file" in gone.output and "writable" not in gone.output
    assert "Traceback" not in perm.output + gone.output


def test_bad_files_and_flags_are_one_error_line(tmp_path):
    def fails(*args, message):
        out = run_here(*args)
        assert out.returncode != 0 and "Traceback" not in out.stderr, (args, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error:") and message in lines[0], (args, out.stderr)
    for seeds in ("-1", "0-", "1-3-5", "2-1", "a"):
        fails("reproduce", f"--seeds={seeds}", "--artifacts", str(tmp_path), message="bad seed")
    fails("reproduce", "--artifacts", str(tmp_path / "mistyped"), message="does not exist")
    fails("figures", "--artifacts", str(tmp_path / "mistyped"), message="does not exist")
    fails("train", "--env", "hopper", "--arch", "simple", "--artifacts", "", message="--artifacts is empty")
    fails("train", "--env", "hopper", "--arch", "simple", "--sigma", "0.30000000001", "--artifacts", str(tmp_path),
          message="at most 3 decimals")
    fails("eval", "--env", "hopper", "--arch", "dmap", "--artifacts", str(tmp_path / "mistyped"), message="does not exist")
    assert not (tmp_path / "mistyped").exists()
    smoke = ["train", "--env", "hopper", "--arch", "simple", "--sigma", "0.3", "--profile", "smoke",
             "--artifacts", str(tmp_path)]
    fails(*smoke, "--device", "cuda", message="--device cuda") if not torch.cuda.is_available() else None
    assert list(tmp_path.iterdir()) == []                              # a refused run leaves no directory
    assert run_here(*smoke).returncode == 0
    d = tmp_path / "hopper" / "simple" / "sigma0.3" / "seed0"
    (d / "curve.csv").write_text("env_step,train_return\n1,2,3,4\nx")
    fails("figures", "--which", "curves", "--profile", "smoke", "--seeds", "0", "--out", str(tmp_path / "f"),
          "--artifacts", str(tmp_path), message="curve.csv is corrupt")
    (d / "meta.json").write_text((d / "meta.json").read_text()[:40])
    fails(*smoke, message="meta.json is corrupt")
    (d / "config.json").write_text("{")
    fails(*smoke, message="config.json is corrupt")


def test_files_keep_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        dmap.write_atomic(tmp_path / "a.json", "{}")
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(old)
    dmap.write_atomic(tmp_path / "b.json", "{}")
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o666 & ~old


def test_read_only_artifacts_still_print_the_tables(tmp_path, monkeypatch):
    from click.testing import CliRunner
    _fixture_results(tmp_path, {"simple": 0.0, "oracle": 50.0})
    real = dmap.write_atomic

    def read_only(path, data):
        if Path(path).is_relative_to(tmp_path):
            raise PermissionError(30, "Read-only file system", str(path))
        return real(path, data)
    monkeypatch.setattr(dmap, "write_atomic", read_only)
    args = ["reproduce", "--profile", "smoke", "--envs", "hopper", "--sigmas", "0.3", "--seeds", "0-1",
            "--tables", "tab:simple_oracle", "--artifacts", str(tmp_path)]
    out = CliRunner().invoke(dmap.cli, args)
    assert out.exit_code == 0 and "| σ = 0.3 |" in out.output and "tables printed only" in out.output
    elsewhere = tmp_path.parent / (tmp_path.name + "_tables")
    out = CliRunner().invoke(dmap.cli, args + ["--out", str(elsewhere)])
    assert out.exit_code == 0 and (elsewhere / "simple_oracle.md").exists()
    named = CliRunner().invoke(dmap.cli, args + ["--out", str(tmp_path / "mine")])   # a directory asked for: an error
    assert named.exit_code == 1 and "Read-only file system" in named.output and "tables printed only" not in named.output


def test_table_cells_from_result_files(tmp_path):
    """mean +- SEM over (seed, body) episodes and the paired t-test agree with scipy."""
    from scipy import stats
    rng = np.random.default_rng(0)
    data = {}
    for arch, shift in (("simple", 0.0), ("oracle", 80.0)):
        for seed in (0, 1):
            returns = rng.normal(1000 + shift, 50, 100)
            data[arch, seed] = returns
            _write_eval(tmp_path, dmap.Cell("hopper", arch, 0.3, seed), 0.3, returns=returns.tolist(), lengths=[1000] * 100)
    table = dmap.build_table("tab:simple_oracle", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1], "smoke")
    all_simple = np.concatenate([data["simple", 0], data["simple", 1]])
    simple_cell, oracle_cell = table["rows"][0][1], table["rows"][0][2]
    assert not simple_cell[1] and dmap.cell_text(simple_cell[0]) == f"{all_simple.mean():.0f} ± {stats.sem(all_simple):.0f}, speed —"
    p = stats.ttest_rel((data["simple", 0] + data["simple", 1]) / 2,
                        (data["oracle", 0] + data["oracle", 1]) / 2).pvalue
    diff, p_ours, n = dmap.paired_test({0: data["simple", 0], 1: data["simple", 1]},
                                       {0: data["oracle", 0], 1: data["oracle", 1]})
    assert p_ours == pytest.approx(p) and n == 2
    assert diff == pytest.approx(np.mean(data["oracle", 0] + data["oracle", 1] - data["simple", 0] - data["simple", 1]) / 2)
    assert f"Hopper σ = 0.3: Oracle − Simple = {diff:+.0f} per body, p = {p:.2g} (2 seed(s) paired)" in table["tests"]
    assert p < 1e-3 and oracle_cell[1] is True
    partial = dmap.build_table("tab:simple_oracle", dmap.Artifacts(tmp_path), ["hopper"], [0.3], [0, 1, 2], "smoke")
    assert "(2/3 seeds)" in dmap.cell_text(partial["rows"][0][1][0])


# --- Figures ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def figure_grid(tmp_path_factory):
    """Smoke cells, one seed: hopper sigma 0.3 (every arch, evaluated on 3 bodies) and ant dmap."""
    root = tmp_path_factory.mktemp("figures")
    cells = [("hopper", a, 0.3, 0) for a in ("simple", "oracle", "tcn", "dmap", "rma")] + [("ant", "dmap", 0.3, 0)]
    assert not dmap.run_grid(dmap.Artifacts(root), cells, "smoke", 3, 2, True, log=lambda *_: None)   # 2 jobs: CI has 2 cores
    return root


def test_every_figure_builds_from_a_smoke_grid(figure_grid):
    out = run_cli("figures", "--profile", "smoke", "--envs", "hopper", "--sigmas", "0.3", "--seeds", "0",
                  "--bodies", "3", "--analysis-bodies", "3", "--episode-steps", "60", "--sweep-points", "2",
                  "--artifacts", str(figure_grid))
    assert out.returncode == 0, out.stderr
    for name in dmap.FIGURES:
        for ext in ("png", "pdf"):
            assert (figure_grid / "figures" / f"{name}.{ext}").stat().st_size > 1000, (name, ext)
    rows = list(csv_module.DictReader(open(figure_grid / "figures" / "adaptation.csv")))
    assert len(rows) == 2 * 2 * (60 // dmap.WINDOW)   # rma, dmap x from rest, switched x 30-step windows
    assert {(r["arch"], r["switched"]) for r in rows} == {(a, s) for a in ("rma", "dmap") for s in ("False", "True")}
    assert (figure_grid / "figures" / "limb_sweep.csv").exists()
    attention = list(csv_module.DictReader(open(figure_grid / "figures" / "attention.csv")))
    joints = dmap.ENV["hopper"].action_names
    n_channels = len(dmap.ENV["hopper"].state_names) + len(joints)
    assert len(attention) == n_channels * len(joints) and {r["joint"] for r in attention} == set(joints)
    for j in joints:   # K is a softmax over each joint's channels: its mean over time sums to 1 too
        assert sum(float(r["mean_K"]) for r in attention if r["joint"] == j) == pytest.approx(1.0, abs=1e-4)
    tangled = csv_module.DictReader(open(figure_grid / "figures" / "umap.csv"))   # smoke hoppers may fall
    assert tangled.fieldnames == ["test_body", "embedding", "observations_mean_Q", "actions_mean_Q", "attention_mean_Q"]
    assert len(q_rows := list(tangled)) <= 3 and all(float(r["attention_mean_Q"]) >= 0 for r in q_rows)


def test_the_embedding_falls_back_to_pca_where_umap_learn_left_only_its_cache(tmp_path, monkeypatch):
    """`pip uninstall umap-learn` leaves numba's __pycache__ in a umap/ folder: an empty namespace
    package that imports, without UMAP in it."""
    if importlib.util.find_spec("umap") is not None:
        pytest.skip("umap-learn is installed here")
    (tmp_path / "umap" / "__pycache__").mkdir(parents=True)
    monkeypatch.syspath_prepend(str(tmp_path))
    x = np.random.default_rng(0).normal(size=(50, 5)) * [5, 3, 1, 1, 1]
    embedded, method = dmap._embed(x)
    assert method == "PCA" and embedded.shape == (50, 3)
    assert np.var(embedded, axis=0)[0] > np.var(embedded, axis=0)[2]   # its first axis: the most variance


def test_the_limb_sweep_draws_a_panel_per_training_sigma_and_names_a_missing_one(figure_grid, tmp_path):
    ctx = {"artifacts": dmap.Artifacts(figure_grid), "profile": "smoke", "seeds": [0], "sweep_points": 2, "episode_steps": 30}
    fig = dmap.fig_limb_sweep({**ctx, "sigmas": [0.3]})
    assert len(fig.axes) == 1 and len(fig.axes[0].lines) >= 4   # one curve per leg
    dmap.save_figure(fig, tmp_path, "limb_sweep")
    rows = list(csv_module.DictReader(open(tmp_path / "limb_sweep.csv")))   # the plotted numbers, 4 legs x 2 points
    assert len(rows) == 8 and {r["leg"] for r in rows} == {"front_left_leg", "front_right_leg", "back_left_leg", "back_right_leg"}
    plotted = [y for bars in fig.axes[0].containers for y in bars.lines[0].get_ydata()]   # each leg's errorbar line
    np.testing.assert_allclose([float(r["mean_return"]) for r in rows], plotted)
    assert [float(r["shortened_pct"]) for r in rows[:2]] == [0.0, 100.0] and rows[0]["seeds"] == "1"
    with pytest.raises(dmap.MissingCells, match="ant/dmap/sigma0.5/seed0"):
        dmap.fig_limb_sweep({**ctx, "sigmas": [0.3, 0.5]})


def test_a_figure_with_missing_cells_says_which_and_the_others_build(tmp_path):
    out = run_cli("figures", "--which", "curves,bodies", "--profile", "smoke", "--seeds", "0",
                  "--artifacts", str(tmp_path))
    assert out.returncode != 0 and "hopper/simple/sigma0.3/seed0" in out.stderr and "Traceback" not in out.stderr
    assert (tmp_path / "figures" / "bodies.png").exists() and not (tmp_path / "figures" / "curves.png").exists()


def test_partial_draws_the_cells_there_are_and_names_the_missing_ones(figure_grid, tmp_path):
    """Hopper has every arch, Ant only DMAP: --partial writes the figures and names Ant's gaps."""
    args = ["figures", "--which", "curves,intensity", "--profile", "smoke", "--envs", "hopper,ant", "--seeds", "0",
            "--bodies", "3", "--out", str(tmp_path), "--artifacts", str(figure_grid)]
    assert run_cli(*args).returncode != 0 and not (tmp_path / "curves.png").exists()
    out = run_cli(*args, "--partial")
    assert out.returncode == 0, out.stderr
    assert "curves: wrote" in out.stdout and "3 cells missing (learning curves" in out.stdout   # ant simple, oracle, tcn
    assert "intensity: wrote" in out.stdout and "2 cells missing (reward vs perturbation" in out.stdout   # ant oracle, tcn
    ctx = {"artifacts": dmap.Artifacts(figure_grid), "profile": "smoke", "envs": ["hopper", "ant"], "sigmas": [0.3],
           "seeds": [0], "partial": True, "gaps": {}}
    fig = dmap.fig_curves(ctx)
    assert ctx["gaps"] == {"learning curves": [f"ant/{a}/sigma0.3/seed0" for a in ("simple", "oracle", "tcn")]}
    assert any("ant/oracle/sigma0.3/seed0" in text.get_text() for text in fig.texts)


def test_the_intensity_speeds_leave_out_the_falls():
    """A body's speed is its mean over the seeds in which it lasted FELL_STEPS: a topple over a few
    steps (9 m/s, 11 m/s) is not a gait; a body that fell in every seed has none."""
    data = {"speeds": {0: [0.5, 9.0, 0.2, 4.0], 1: [0.7, 0.3, 11.0, 6.0]},
            "lengths": {0: [1000, 12, 1000, 3], 1: [1000, 1000, 5, 7]}}

    class Cached:   # the two fields of one Point's seeds, as Artifacts.results returns them
        def results(self, point, seeds, test_sigma, n_bodies, profile, field):
            return {k: v for k, v in data[field].items() if k in seeds}

    ctx = {"artifacts": Cached(), "seeds": [0, 1], "n_bodies": 4, "profile": "smoke"}
    speeds = dmap._gait_speeds(ctx, "hopper", "oracle", 0.3, 0.7)
    np.testing.assert_allclose(speeds[:3], [0.6, 0.3, 0.2])
    assert np.isnan(speeds[3])
    assert dmap._gait_speeds({**ctx, "seeds": [0, 1, 2]}, "hopper", "oracle", 0.3, 0.7) is None   # seed 2 missing


def test_normalised_rewards_split_iid_ood_as_the_paper_and_drop_negative_oracles():
    assert dmap.split_tests(0.3) == {"IID": [0.1, 0.3], "OOD": [0.5, 0.7]}   # IID: test σ <= train σ
    ratios, dropped = dmap.oracle_ratios([500.0, -300.0, 200.0, 10.0], [1000.0, -100.0, 0.0, 20.0])
    np.testing.assert_allclose(ratios, [0.5, 0.5])   # -300 / -100 = 3 would read as 3x Oracle
    assert dropped == 2


def test_tangling_matches_a_hand_computed_value():
    x = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])   # dx: (1,0), (0,1), (-1,0)
    q = dmap.tangling(x, eps=0.5)
    # t = 0: vs t' = 2, ||dx0 - dx2||^2 = 4, ||x0 - x2||^2 = 2 -> 4 / 2.5 = 1.6 (the max)
    assert q[0] == pytest.approx(1.6) and q.shape == (3,)
    assert q[1] == pytest.approx(max(2 / (1 + 0.5), 2 / (1 + 0.5)))


def test_sigmoid_fit_recovers_known_parameters():
    x = np.linspace(0, 3, 200)
    true = (1500.0, 0.3, 1.2, 100.0)
    y = dmap.sigmoid(x, *true) + np.random.default_rng(0).normal(0, 5, x.size)
    np.testing.assert_allclose(dmap.fit_sigmoid(x, y), true, rtol=0.05)


# --- Committed results --------------------------------------------------------------------------

COMMITTED = dmap.Artifacts(dmap.ROOT / "artifacts")


def committed_cells():
    cells = [COMMITTED.cell_at(p.parent) for p in COMMITTED.root.glob("*/*/sigma*/seed*/meta.json")]
    return sorted(COMMITTED.dir(c) for c in cells if COMMITTED.eval_path(c, c.sigma).exists())


def test_committed_cells_re_evaluate_to_their_stored_returns_on_the_cpu_that_evaluated_them():
    """Bit for bit on the same CPU model; another CPU rounds differently in MKL / oneDNN and an
    episode can diverge (on an AMD EPYC, DMAP seed 2's first σ 0.3 body hops for 1000 steps where
    the Intel CPU that evaluated it recorded a fall at step 153), so a cell evaluated elsewhere is
    re-evaluated twice here instead, which must agree."""
    cells = committed_cells()
    if not cells:
        pytest.skip("no trained cells are committed under artifacts/")

    def stored(d):
        c = dmap.Artifacts.cell_at(d)
        return c, json.loads(COMMITTED.eval_path(c, c.sigma).read_text())
    here = [d for d in cells if stored(d)[1].get("machine") == dmap.machine()]
    cell, evals = stored((here or cells)[0])
    actor, cfg = dmap.load_policy(COMMITTED.dir(cell))
    assert cfg["profile"] == evals["profile"] and evals["policy_sha256"] == json.loads(
        (COMMITTED.dir(cell) / "meta.json").read_text())["policy_sha256"]
    bodies = dmap.load_testset(cell.env, cell.sigma)[0][:3]
    out = dmap.evaluate_bodies(actor, cell.env, bodies, range(3))
    if not here:
        again = dmap.evaluate_bodies(actor, cell.env, bodies, range(3))
        assert all(np.array_equal(out[k], again[k]) for k in out)
        pytest.skip(f"no committed eval was made on this CPU ({dmap.machine()['cpu_model']}); re-evaluation here repeats")
    assert np.round(out["returns"], 6).tolist() == evals["returns"][:3]
    assert out["lengths"].tolist() == evals["lengths"][:3]
    assert np.round(out["speeds"], 6).tolist() == evals["speeds"][:3]


def test_a_quick_look_with_few_bodies_never_touches_the_committed_results(tmp_path):
    cells = [d for d in committed_cells() if COMMITTED.cell_at(d).env == "hopper"]   # the copy below
    if not cells:
        pytest.skip("no trained cells are committed under artifacts/")
    shutil.copytree(dmap.ROOT / "artifacts" / "hopper", tmp_path / "hopper")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    env_name, arch, sigma, seed = dataclasses.astuple(dmap.Artifacts.cell_at(cells[0]))
    out = run_here("reproduce", "--bodies", "3", "--envs", env_name, "--archs", arch, "--sigmas", str(sigma),
                  "--seeds", str(seed), "--out", str(tmp_path / "tables"), "--artifacts", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert run_here("eval", "--env", env_name, "--arch", arch, "--sigma", str(sigma), "--seed", str(seed),
                   "--bodies", "3", "--test-sigma", str(sigma), "--artifacts", str(tmp_path)).returncode == 0
    assert {p: p.read_bytes() for p in before} == before                # every committed file as it was
    assert dmap.Artifacts(tmp_path).eval_path(dmap.Cell(env_name, arch, sigma, seed), sigma, 3).exists()
    # --train evaluates a trained cell of the profile asked for as it is (an older config's too):
    # no refusal, no retraining
    profile = json.loads((COMMITTED.dir(dmap.Cell(env_name, "simple", sigma, 0)) / "meta.json").read_text())["profile"]
    out = run_here("reproduce", "--train", "--bodies", "2", "--envs", env_name, "--archs", "simple", "--sigmas",
                  str(sigma), "--seeds", "0", "--profile", profile, "--out", str(tmp_path / "tables"),
                  "--artifacts", str(tmp_path))
    assert out.returncode == 0 and "[1/1] " + dmap.Cell(env_name, "simple", sigma, 0).label + ": done" in out.stdout
    assert {p: p.read_bytes() for p in before} == before


def test_verify_passes_on_committed_cells_and_names_each_broken_file(tmp_path, monkeypatch):
    cells = [COMMITTED.dir(dmap.Cell("hopper", "simple", 0.3, seed)) for seed in (0, 1)]
    if not all((d / "meta.json").exists() for d in cells):
        pytest.skip("the committed Hopper Simple cells are not here")
    for d in cells:
        shutil.copytree(d, tmp_path / d.relative_to(COMMITTED.root))
    out = run_cli("verify", "--bodies", "1", "--artifacts", str(tmp_path))
    assert out.returncode == 0, out.stderr
    n = sum(1 for d in cells for _ in d.glob("eval_sigma*.json"))
    assert f"checksums: {n} eval files of 2 cells pass, 0 problems" in out.stdout and "consistent" in out.stdout
    seed0, seed1 = (tmp_path / d.relative_to(COMMITTED.root) for d in cells)
    edited = seed0 / "eval_sigma0.1.json"
    good = edited.read_text()
    edited.write_text(json.dumps(json.loads(good) | {"returns": [5000.0] * 100}) + "\n")
    out = run_cli("verify", "--bodies", "0", "--artifacts", str(tmp_path))
    fails = [line for line in out.stderr.splitlines() if line.startswith("FAIL")]
    assert out.returncode == 1 and len(fails) == 1 and str(edited) in fails[0] and "checksum" in fails[0]
    assert not dmap.Artifacts(tmp_path).results(dmap.Point("hopper", "simple", 0.3), [0], 0.1)   # never counted
    edited.write_text(good)
    shutil.copy(seed1 / "policy.pt", seed0 / "policy.pt")                 # a swapped policy
    out = run_cli("verify", "--bodies", "0", "--artifacts", str(tmp_path))
    fails = [line for line in out.stderr.splitlines() if line.startswith("FAIL")]
    assert out.returncode == 1 and len(fails) == 1 and str(seed0) in fails[0]
    shutil.copy(cells[0] / "policy.pt", seed0 / "policy.pt")
    shutil.copytree(dmap.TESTSET_DIR, tmp_path / "testsets")              # an edited test set
    monkeypatch.setattr(dmap, "TESTSET_DIR", tmp_path / "testsets")
    monkeypatch.setattr(dmap, "ROOT", tmp_path)
    path = dmap.testset_path("hopper", 0.5)
    path.write_text(path.read_text().replace('"bodies": [\n    [', '"bodies": [\n    [0.1', 1))
    problems, passed = dmap.verify_integrity(tmp_path)
    assert problems == ["test set testsets/hopper_sigma0.5.json was edited or is corrupt (checksum mismatch): "
                        "restore it with `git checkout -- artifacts/testsets`"] and len(passed) == n - 2


def test_verify_is_bit_for_bit_on_the_cpu_that_evaluated_and_statistical_elsewhere(tmp_path):
    cell = dmap.Cell("hopper", "simple", 0.1, 0)
    dmap.train(smoke_cfg(), tmp_path, progress=False, log=lambda *_: None)
    path, = dmap.evaluate_cell(tmp_path, cell, test_sigmas=[0.1], n_bodies=2, log=lambda *_: None)
    ok, line = dmap._reevaluate((tmp_path, cell, 0.1, "ours", path, 2))
    assert ok and "2 bodies bit-identical on the CPU that wrote them" in line
    data = json.loads(path.read_text())
    path.write_text(json.dumps(data | {"returns": [data["returns"][0] + 1e-3, data["returns"][1]]}))
    ok, line = dmap._reevaluate((tmp_path, cell, 0.1, "ours", path, 2))
    assert not ok and "differ on the CPU that wrote them" in line
    path.write_text(json.dumps(data | {"machine": {"cpu_model": "Another CPU", "torch_cpu_capability": "NONE"}}))
    ok, line = dmap._reevaluate((tmp_path, cell, 0.1, "ours", path, 2))
    assert ok and "written on Another CPU, re-evaluated here: mean difference +0.0 ± 0.0 over 2 bodies" in line


def test_the_images_default_command_prints_the_scorecard_from_the_committed_artifacts(tmp_path):
    dockerfile = (dmap.ROOT / "Dockerfile").read_text()
    cmd = json.loads(dockerfile.split("\nCMD ", 1)[1].replace("\\\n", ""))
    assert cmd[:3] == ["python", "dmap.py", "reproduce"] and cmd[-2:] == ["--out", "/tmp/tables"]
    # on a copy of the committed artifacts: a local run in progress, or a cell trained and not yet
    # evaluated (which reproduce would evaluate), is not the image's
    tracked = subprocess.run(["git", "-C", str(dmap.ROOT), "ls-files", "artifacts"], capture_output=True,
                             text=True).stdout.split()
    for f in tracked:
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(dmap.ROOT / f, tmp_path / f)
    out = subprocess.run([sys.executable, str(dmap.ROOT / "dmap.py"), *cmd[2:-1], str(tmp_path / "tables"),
                          "--artifacts", str(tmp_path / "artifacts")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "trained but not evaluated 0" in out.stdout   # it only reads what is committed
    assert "| Ant σ=0.3 |" in out.stdout and "| Hopper σ=0.3 |" in out.stdout and "paper verdicts: " in out.stdout
    assert (tmp_path / "tables" / "verdicts.md").exists()


def test_dockerfile_runs_the_readmes_install_line():
    readme, dockerfile = (dmap.ROOT / "README.md").read_text(), (dmap.ROOT / "Dockerfile").read_text()
    runs = [line.split("RUN ", 1)[1].strip() for line in dockerfile.splitlines() if line.startswith("RUN pip")]
    assert runs and all(f"\n{cmd}\n" in readme for cmd in runs)
    assert re.search(r"^FROM python:\d+\.\d+\.\d+-", dockerfile, re.M) and "PYTHONUNBUFFERED=1" in dockerfile
    assert re.search(r"^USER (?!root|0)", dockerfile, re.M)
    check = next(line.split("RUN ", 1)[1] for line in dockerfile.splitlines() if "torch.version.cuda" in line)
    assert check.startswith('python -c "') and "the CPU wheel index was not reached" in check
    code = check[len('python -c "'):-1]
    assert subprocess.run([sys.executable, "-c", code]).returncode == (0 if torch.version.cuda is None else 1)


def test_readme_links_name_its_headings_and_files():
    """Every in-page link of the README names one of its headings (GitHub's anchors: lower case,
    punctuation dropped, spaces as hyphens), and every image or file it links is in the repository."""
    readme = (dmap.ROOT / "README.md").read_text()
    prose = re.sub(r"^```.*?^```", "", readme, flags=re.M | re.S)   # a "# comment" in a code block is no heading
    anchors = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
               for h in re.findall(r"^#{1,6} (.+)$", prose, re.M)}
    links = re.findall(r"\]\(([^)\s]+)\)", prose)
    assert [a for a in links if a.startswith("#") and a[1:] not in anchors] == []
    files = [f for f in links if not f.startswith(("#", "http"))]
    assert files and [f for f in files if not (dmap.ROOT / f).exists()] == []


def test_committed_artifacts_stay_small():
    tracked = subprocess.run(["git", "-C", str(dmap.ROOT), "ls-files", "artifacts"], capture_output=True,
                             text=True).stdout.split()
    # the σ = 0.3 grid's bound (16.5 MB with 23 of its 36 cells; each cell ~0.2-0.35 MB, figures ~4 MB)
    assert sum((dmap.ROOT / f).stat().st_size for f in tracked) < 40 * 2**20
    assert not [f for f in tracked if f.endswith(("checkpoint.pt", ".lock", ".tmp"))]
    # a run in progress may travel as its warm start (no replay buffer): small, and only where no cell is done
    for f in (f for f in tracked if f.endswith("warmstart.pt")):
        assert (dmap.ROOT / f).stat().st_size < 8 * 2**20 and not (dmap.ROOT / f).with_name("meta.json").exists()
