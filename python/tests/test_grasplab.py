"""The Python package against grasplab itself: Gymnasium's checks, the same episodes as
``grasplab collect`` on either device, a random-policy loop's rate, and clear errors.

The episode test runs the grasplab binary named by GRASPLAB_BIN (tests/python.rs sets it
to the one cargo built); the GPU case needs a wgpu adapter (lavapipe in CI).
"""

import json
import os
import pathlib
import subprocess
import time
import zlib

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from safetensors.numpy import load_file

import grasplab

RES = 16


def gpu_available():
    try:
        grasplab.make_vec(num_envs=1, resolution=RES, device="gpu")
        return True
    except RuntimeError:
        return False


DEVICES = ["cpu"] + (["gpu"] if os.environ.get("CI") == "true" or gpu_available() else [])


def test_gymnasium_checks_pass():
    check_env(grasplab.make(resolution=RES), skip_render_check=True)
    env = grasplab.make_vec(num_envs=5, resolution=RES)
    assert env.metadata["autoreset_mode"] in ("same-step", getattr(
        getattr(gym.vector, "AutoresetMode", None), "SAME_STEP", None))
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert env.single_action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    for _ in range(12):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert rew.dtype == np.float32 and rew.shape == (5,)
        assert not (term & trunc).any(), "terminated and truncated are exclusive"
        assert not (info["success"] & ~term & ~trunc).any(), "success only at an episode end"
        if (term | trunc).any():
            assert info["_final_obs"].tolist() == (term | trunc).tolist()
    # a seeded reset repeats its episodes
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    assert (a["rgb"] == b["rgb"]).all() and (a["depth"] == b["depth"]).all()


def collect(tmp_path, n, seed):
    out = tmp_path / "d"
    cmd = [os.environ["GRASPLAB_BIN"], "collect", "--device", "cpu", "--policy", "random",
           "--resolution", str(RES), "--trajectories", str(n), "--envs", str(n),
           "--seed", str(seed), "--out", str(out), "--json"]
    subprocess.run(cmd, check=True, capture_output=True)
    manifest = json.loads((out / "manifest.json").read_text())
    return [load_file(str(out / s["file"])) for s in manifest["shards"]]


@pytest.mark.skipif("GRASPLAB_BIN" not in os.environ, reason="needs the grasplab binary")
@pytest.mark.parametrize("device", DEVICES)
def test_the_same_actions_give_collects_episodes(tmp_path, device):
    """Env i's first episode replayed with trajectory i's actions gives its rewards and
    ends exactly and its observations bit for bit on the CPU reference; on the GPU the
    ray caster's float rounding may move a pixel by one quantisation step."""
    tol = 0 if device == "cpu" else 1

    def same(a, b):
        return (np.abs(a.astype(np.int64) - b.astype(np.int64)) <= tol).all()

    n, seed = 12, 5
    (shard,) = collect(tmp_path, n, seed)
    env = grasplab.make_vec("single", num_envs=n, seed=seed, resolution=RES, device=device)
    obs, _ = env.reset()
    start, length = shard["traj_start"], shard["traj_len"]
    ended = np.zeros(n, bool)
    for t in range(int(length.max())):
        idx = np.minimum(start + t, start + length - 1)
        live = t < length
        # the observation each live env acts on is the dataset's s_t
        assert same(obs["rgb"][live], shard["obs_rgb"][idx[live]]), f"rgb at t={t}"
        assert same(obs["depth"][live], shard["obs_depth"][idx[live]]), f"depth at t={t}"
        actions = np.where(live[:, None], shard["action"][idx], 0.0).astype(np.float32)
        obs, rew, term, trunc, info = env.step(actions)
        for i in np.flatnonzero(live & ~ended):
            j = idx[i]
            assert rew[i] == shard["reward"][j], (i, t)
            assert term[i] == bool(shard["terminated"][j]), (i, t)
            assert trunc[i] == bool(shard["truncated"][j]), (i, t)
            if term[i] or trunc[i]:
                ended[i] = True
                f = info["final_obs"][i]
                assert same(f["rgb"], shard["final_rgb"][i])
                assert same(f["depth"], shard["final_depth"][i])
                assert info["success"][i] == (shard["reward"][j] == 1.0)
    assert ended.all(), "every first episode ended with its trajectory"


@pytest.mark.parametrize("device", DEVICES)
def test_a_random_policy_loop_reports_its_rate(device):
    env = grasplab.make_vec("multi", num_envs=256, seed=0, resolution=32, device=device)
    env.reset()
    t0, steps, episodes = time.perf_counter(), 0, 0
    for _ in range(20):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += env.num_envs
        episodes += int((term | trunc).sum())
    rate = steps / (time.perf_counter() - t0)
    print(f"\n{device}: {rate:.0f} env steps/s ({env.device}), {episodes} episodes")
    assert episodes > 0 and rate > 0


def test_evaluation_uses_graspl_eval_scenes_and_is_deterministic():
    # grasplab's evaluation scenes start at global env id 2^31 (sim::EVAL_ENV_BASE), apart
    # from every dataset's trajectory ids
    assert grasplab._native.eval_env_base() == 2**31
    a, _ = grasplab.eval_vec(episodes=8, seed=3, resolution=RES).reset()
    b, _ = grasplab.make_vec(num_envs=8, seed=3, resolution=RES).reset()
    assert (a["rgb"] != b["rgb"]).any()
    down = lambda o: np.tile(np.float32([0, 0, -1, 0]), (o["rgb"].shape[0], 1))
    r1 = grasplab.evaluate(down, episodes=40, seed=3, resolution=RES)
    r2 = grasplab.evaluate(down, episodes=40, seed=3, resolution=RES)
    assert r1 == r2
    assert r1["episodes"] == 40 and 0 <= r1["successes"] <= 40
    assert r1["ci95"][0] <= r1["gsr"] <= r1["ci95"][1]
    assert 1 <= r1["mean_length"] <= grasplab.make_vec(num_envs=1, resolution=RES).t_max


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"scene": "sinlge"}, "scene"),
        ({"objects": "held_out"}, "objects"),
        ({"action_frame": "camera"}, "action_frame"),
        ({"device": "tpu"}, "device"),
        ({"resolution": 5}, "sim.resolution"),
        ({"num_envs": 0}, "num_envs"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_arguments_raise_value_errors_that_name_them(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        grasplab.make_vec(**kwargs)


def test_bad_actions_raise_value_errors():
    env = grasplab.make_vec(num_envs=3, resolution=RES)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.array([[0, 0, 0, 0], [np.nan, 0, 0, 0], [0, 0, 0, 0]], np.float32))


def test_the_readme_example_runs_as_written(capsys):
    readme = (pathlib.Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = readme.split("<!-- python-example -->")[1].split("<!-- /python-example -->")[0]
    code = block.split("```python")[1].split("```")[0]
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "'gsr'" in out and "'episodes': 100" in out, out


@pytest.mark.skipif("GRASPLAB_BIN" not in os.environ, reason="needs the grasplab binary")
def test_exported_weights_give_grasplabs_q_values_in_numpy(tmp_path):
    from grasplab.qnet import QNet

    bin_ = os.environ["GRASPLAB_BIN"]
    run = lambda *a: subprocess.run([bin_, *a], check=True, capture_output=True)
    data, out = tmp_path / "d", tmp_path / "run"
    run("collect", "--device", "cpu", "--policy", "mixed", "--resolution", str(RES),
        "--trajectories", "40", "--envs", "40", "--out", str(data))
    cfg = tmp_path / "tiny.toml"
    cfg.write_text("[train]\nbatch_size = 16\ncql_candidates = 4\n[qnet]\nconv_widths = [8, 8, 8]\n"
                   "hidden = [16, 16]\n[pso]\nparticles = 8\niterations = 2\n")
    run("--config", str(cfg), "train", "--device", "cpu", "--dataset", str(data), "--out",
        str(out), "--iterations", "20", "--eval-every", "0")
    f = tmp_path / "qnet.safetensors"
    run("export-weights", str(out), "--out", str(f), "--probe", "32")
    net = QNet(str(f))
    assert net.meta["resolution"] == str(RES)
    err = net.check()
    assert err < 1e-4, f"numpy Q differs from grasplab's by {err}"
    # and the network is not constant: the probe's Q values differ
    assert np.ptp(net.w["probe.q"]) > 1e-4
    info = json.loads((out / "run.json").read_text())
    assert info["grasplab_version"] == grasplab.__version__
    assert len(info["dataset_manifest_crc32"]) == 8 and info["commit"]


@pytest.mark.skipif("GRASPLAB_BIN" not in os.environ, reason="needs the grasplab binary")
def test_a_dataset_rebuilds_from_its_action_log_byte_for_byte(tmp_path):
    """``grasplab dataset log-actions`` keeps each trajectory's key and actions; the package
    re-simulates the dataset from them with the same bytes, refuses a folder in the way
    unless forced, and names a log that is not there."""
    collect(tmp_path, 7, 3)
    data, log = tmp_path / "d", tmp_path / "d.actions.safetensors"
    subprocess.run([os.environ["GRASPLAB_BIN"], "dataset", "log-actions", str(data),
                    "--out", str(log)], check=True, capture_output=True)
    out = tmp_path / "again"
    r = grasplab.rebuild_dataset(log, out)
    manifest = (data / "manifest.json").read_bytes()
    assert r["trajectories"] == 7
    assert r["manifest_crc32"] == "%08x" % zlib.crc32(manifest)
    assert (out / "manifest.json").read_bytes() == manifest
    for s in json.loads(manifest)["shards"]:
        assert (out / s["file"]).read_bytes() == (data / s["file"]).read_bytes()
    with pytest.raises(RuntimeError, match="--force"):
        grasplab.rebuild_dataset(log, out)
    assert grasplab.rebuild_dataset(log, out, force=True)["manifest_crc32"] == r["manifest_crc32"]
    with pytest.raises(RuntimeError, match="nothing.safetensors"):
        grasplab.rebuild_dataset(tmp_path / "nothing.safetensors", tmp_path / "x")
    assert not (tmp_path / "x").exists()
