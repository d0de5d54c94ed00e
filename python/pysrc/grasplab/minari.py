"""A grasplab dataset as a Minari dataset, lossless: the arrow backend with JPEG encoding off.

    python -m grasplab.minari DATASET_DIR --id grasplab/single-random-v0 [--root DIR]

Each trajectory is one episode: observations {"rgb": uint8 [T + 1, 3, H, W], "depth": uint16
[T + 1, H, W]} (the last is the trajectory's final observation), actions float32 [T, 4],
rewards, terminations and truncations [T] as the shards hold them. The spaces are the vector
env's (grasplab.make_vec), so a policy trained on the Minari dataset acts in grasplab's envs
unchanged. The dataset's metadata holds the grasplab version and commit that exported it, the
source manifest's CRC-32 and its shards' CRC-32s (as the manifest lists them), and its
collection spec.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import zlib

import numpy as np

from . import _native, _spaces


def episodes(dataset_dir: str | pathlib.Path):
    """(trajectory id, episode dict) of every trajectory of a grasplab dataset, in order."""
    from safetensors.numpy import load_file

    d = pathlib.Path(dataset_dir)
    manifest = json.loads((d / "manifest.json").read_text())
    for entry in manifest["shards"]:
        s = load_file(str(d / entry["file"]))
        if "terminated" not in s:
            raise ValueError(f"{entry['file']}: a format-1 shard (no terminated/truncated); "
                             "recollect it with this grasplab")
        for k, (start, n) in enumerate(zip(s["traj_start"], s["traj_len"])):
            sl = slice(int(start), int(start + n))
            yield int(s["traj_id"][k]), {
                "observations": {
                    "rgb": np.concatenate([s["obs_rgb"][sl], s["final_rgb"][k:k + 1]]),
                    "depth": np.concatenate([s["obs_depth"][sl], s["final_depth"][k:k + 1]]),
                },
                "actions": s["action"][sl].astype(np.float32),
                "rewards": s["reward"][sl].astype(np.float64),
                "terminations": s["terminated"][sl].astype(bool),
                "truncations": s["truncated"][sl].astype(bool),
            }


def export(dataset_dir: str | pathlib.Path, dataset_id: str, root: str | None = None):
    """Write the grasplab dataset at `dataset_dir` as the Minari dataset `dataset_id` (under
    `root`, else MINARI_DATASETS_PATH or ~/.minari/datasets); returns the MinariDataset."""
    import os

    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    if root is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(root)
    d = pathlib.Path(dataset_dir)
    manifest_bytes = (d / "manifest.json").read_bytes()
    manifest = json.loads(manifest_bytes)
    spec = manifest["spec"]
    obs_space, act_space = _spaces(int(spec["sim"]["resolution"]))
    buffers = [
        EpisodeBuffer(id=i, **ep)
        for i, (_, ep) in enumerate(episodes(d))
    ]
    ds = minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        observation_space=obs_space,
        action_space=act_space,
        algorithm_name=spec.get("policy"),
        description=f"grasplab dataset {d.name}: {spec['sim']['scene']} scene, "
                    f"{spec['policy']} policy, {manifest['trajectories']} trajectories",
        data_format="arrow",
        jpeg_encoding=False,
    )
    ds.storage.update_metadata({
        "grasplab_version": _native.VERSION,
        "grasplab_commit": _native.COMMIT,
        "grasplab_manifest_crc32": f"{zlib.crc32(manifest_bytes):08x}",
        "grasplab_shard_crc32": json.dumps({s["file"]: s["crc32"] for s in manifest["shards"]}),
        "grasplab_spec": json.dumps(spec, sort_keys=True),
    })
    return ds


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m grasplab.minari", description=__doc__.split("\n")[0])
    p.add_argument("dataset", help="a grasplab dataset directory (with manifest.json)")
    p.add_argument("--id", required=True, help="the Minari dataset id, e.g. grasplab/single-random-v0")
    p.add_argument("--root", help="Minari's datasets folder (default MINARI_DATASETS_PATH or ~/.minari/datasets)")
    a = p.parse_args(argv)
    ds = export(a.dataset, a.id, a.root)
    print(f"{a.id}: {ds.total_episodes} episodes, {ds.total_steps} steps")


if __name__ == "__main__":
    main()
