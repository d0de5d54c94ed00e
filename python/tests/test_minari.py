"""Minari export: a grasplab dataset written as a Minari dataset (arrow, lossless) loads
with minari from PyPI and holds the source shards' episodes, numbers and images exactly."""

import json
import os
import subprocess
import zlib

import numpy as np
import pytest

import minari  # noqa: E402
from safetensors.numpy import load_file  # noqa: E402

import grasplab.minari as gm  # noqa: E402


@pytest.mark.skipif("GRASPLAB_BIN" not in os.environ, reason="needs the grasplab binary")
def test_a_minari_export_loads_with_minari_and_matches_the_shards(tmp_path):
    src = tmp_path / "d"
    subprocess.run(
        [os.environ["GRASPLAB_BIN"], "collect", "--device", "cpu", "--policy", "mixed",
         "--resolution", "16", "--trajectories", "30", "--envs", "30",
         "--shard-trajectories", "12", "--seed", "8", "--out", str(src)],
        check=True, capture_output=True,
    )
    root = tmp_path / "minari"
    gm.main([str(src), "--id", "grasplab/test-mixed-v0", "--root", str(root)])
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    ds = minari.load_dataset("grasplab/test-mixed-v0")
    manifest = json.loads((src / "manifest.json").read_text())
    assert ds.total_episodes == manifest["trajectories"] == 30
    assert ds.total_steps == manifest["transitions"]
    meta = ds.storage.metadata
    assert meta["grasplab_version"] == grasplab_version()
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=os.path.dirname(__file__))
    if head.returncode == 0:  # built from this checkout: the commit it was built at
        assert meta["grasplab_commit"] == head.stdout.strip()
    assert meta["grasplab_manifest_crc32"] == f"{zlib.crc32((src / 'manifest.json').read_bytes()):08x}"
    assert json.loads(meta["grasplab_shard_crc32"]) == {s["file"]: s["crc32"] for s in manifest["shards"]}
    assert meta["data_format"] == "arrow"
    shards = [load_file(str(src / s["file"])) for s in manifest["shards"]]
    eps = list(ds.iterate_episodes())
    k = 0
    for s in shards:
        for j, (start, n) in enumerate(zip(s["traj_start"], s["traj_len"])):
            ep, sl = eps[k], slice(int(start), int(start + n))
            assert len(ep) == n
            assert (ep.actions == s["action"][sl]).all()
            assert (ep.rewards == s["reward"][sl]).all()
            assert (ep.terminations == s["terminated"][sl].astype(bool)).all()
            assert (ep.truncations == s["truncated"][sl].astype(bool)).all()
            if k % 7 == 0:  # a few observations, bit for bit (no JPEG)
                assert (ep.observations["rgb"][:-1] == s["obs_rgb"][sl]).all()
                assert (ep.observations["depth"][:-1] == s["obs_depth"][sl]).all()
                assert (ep.observations["rgb"][-1] == s["final_rgb"][j]).all()
            k += 1
    assert k == 30
    assert sum(float(e.rewards.sum()) for e in eps) == sum(float(s["reward"].sum()) for s in shards)


def grasplab_version():
    import grasplab
    return grasplab.__version__
