"""grasplab's batched top-down grasping simulator from Python, as a Gymnasium vector env.

    import grasplab
    env = grasplab.make_vec("single", num_envs=64, seed=0, resolution=32)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Observations are a dict of batched numpy arrays, packed exactly as grasplab's datasets
store them (docs/dataset-format.md):

- ``obs["rgb"]``: uint8 [N, 3, H, W], the wrist camera's colour, channel-major;
- ``obs["depth"]``: uint16 [N, H, W], depth as round(65535 * d) of the simulator's
  normalised depth d in [0, 1].

An action is a float32 vector in [-1, 1]^4: (dx, dy, dz, dphi), in the gripper's frame
("gripper", default) or the bin's ("world"). ``terminated`` marks an episode the gripper
ended by closing (a grasp attempt), ``truncated`` one ended by the step limit alone;
``info["success"]`` is True where the attempt grasped the object. An env whose episode
ended starts its next one in the same step (Gymnasium's same-step autoreset): the returned
observation is the new episode's first, and the last one is in ``info["final_obs"]``.

The same seed gives the same episodes as ``grasplab collect --seed``: env i's first episode
is the dataset's trajectory i. ``eval_vec`` and ``evaluate`` use grasplab's evaluation
scenes, the ones ``grasplab eval --seed`` and every learner's evaluation use.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from . import _native

__all__ = ["GraspVectorEnv", "GraspEnv", "make_vec", "make", "eval_vec", "evaluate",
           "rebuild_dataset"]
__version__ = _native.VERSION

try:  # Gymnasium >= 1.1 names the autoreset modes
    _SAME_STEP = gym.vector.AutoresetMode.SAME_STEP
except AttributeError:  # Gymnasium 1.0
    _SAME_STEP = "same-step"


def _spaces(resolution: int):
    obs = spaces.Dict(
        {
            "rgb": spaces.Box(0, 255, (3, resolution, resolution), np.uint8),
            "depth": spaces.Box(0, 65535, (resolution, resolution), np.uint16),
        }
    )
    act = spaces.Box(-1.0, 1.0, (4,), np.float32)
    return obs, act


def _obs(rgb: bytes, depth: bytes, n: int, res: int) -> dict[str, np.ndarray]:
    return {
        "rgb": np.frombuffer(rgb, np.uint8).reshape(n, 3, res, res),
        "depth": np.frombuffer(depth, np.uint16).reshape(n, res, res),
    }


def _actions(actions: Any, n: int) -> bytes:
    a = np.asarray(actions, dtype=np.float32)
    if a.shape != (n, 4):
        raise ValueError(f"actions: shape {a.shape}, expected ({n}, 4)")
    return np.ascontiguousarray(a, dtype="<f4").tobytes()


class GraspVectorEnv(gym.vector.VectorEnv):
    """N grasping envs of one scene, stepped together on the CPU reference or the GPU."""

    metadata = {"autoreset_mode": _SAME_STEP, "render_modes": []}

    def __init__(
        self,
        scene: str = "single",
        num_envs: int = 16,
        seed: int = 0,
        resolution: int = 32,
        objects: str = "train",
        action_frame: str = "gripper",
        device: str = "cpu",
        env_base: int = 0,
    ):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: {num_envs!r} is not a positive integer")
        if not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed: {seed!r} is not a non-negative integer")
        if env_base + num_envs > 2**32:
            raise ValueError(f"env_base + num_envs: {env_base + num_envs} is over 2^32")
        self._sim = _native.Sim(
            scene, num_envs, seed, resolution, objects, action_frame, device, env_base
        )
        self.num_envs = num_envs
        self.resolution = resolution
        self.t_max = self._sim.t_max
        self.device = self._sim.device
        self.single_observation_space, self.single_action_space = _spaces(resolution)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Every env back to its first episode (of ``seed``, or of the env's seed)."""
        super().reset(seed=seed)
        rgb, depth = self._sim.reset(seed)
        return _obs(rgb, depth, self.num_envs, self.resolution), {}

    def step(self, actions):
        n, res = self.num_envs, self.resolution
        rgb, depth, rew, term, trunc, succ, frgb, fdepth = self._sim.step(_actions(actions, n))
        terminated = np.frombuffer(term, np.uint8).astype(bool)
        truncated = np.frombuffer(trunc, np.uint8).astype(bool)
        ended = terminated | truncated
        info: dict[str, Any] = {"success": np.frombuffer(succ, np.uint8).astype(bool)}
        if ended.any():
            final = _obs(frgb, fdepth, n, res)
            final_obs = np.empty(n, dtype=object)
            for i in np.flatnonzero(ended):
                final_obs[i] = {k: v[i] for k, v in final.items()}
            info["final_obs"] = final_obs
            info["_final_obs"] = ended
        return (
            _obs(rgb, depth, n, res),
            np.frombuffer(rew, np.float32).copy(),
            terminated,
            truncated,
            info,
        )


class GraspEnv(gym.Env):
    """One grasping env (a vector env of one, reset to a new scene each episode)."""

    metadata = {"render_modes": []}

    def __init__(self, scene="single", seed=0, resolution=32, objects="train",
                 action_frame="gripper", device="cpu"):
        self._args = (scene, seed, resolution, objects, action_frame, device)
        self.observation_space, self.action_space = _spaces(resolution)
        self._seed, self._episode = seed, 0
        self._vec: GraspVectorEnv | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed, self._episode = seed, 0
        scene, _, res, objects, frame, device = self._args
        # each episode is the first of its own global env id: a new scene every reset
        self._vec = GraspVectorEnv(scene, 1, self._seed, res, objects, frame, device,
                                   env_base=self._episode)
        self._episode += 1
        obs, _ = self._vec.reset()
        return {k: v[0] for k, v in obs.items()}, {}

    def step(self, action):
        if self._vec is None:
            raise RuntimeError("step before reset")
        a = np.asarray(action, dtype=np.float32).reshape(1, 4)
        obs, rew, term, trunc, info = self._vec.step(a)
        if term[0] or trunc[0]:
            obs = info["final_obs"][0]
        else:
            obs = {k: v[0] for k, v in obs.items()}
        return obs, float(rew[0]), bool(term[0]), bool(trunc[0]), {"success": bool(info["success"][0])}


def make_vec(scene: str = "single", num_envs: int = 16, seed: int = 0, resolution: int = 32,
             objects: str = "train", action_frame: str = "gripper",
             device: str = "cpu") -> GraspVectorEnv:
    """A vector env of ``num_envs`` envs: env i's first episode is trajectory i of
    ``grasplab collect --seed seed`` with the same scene settings."""
    return GraspVectorEnv(scene, num_envs, seed, resolution, objects, action_frame, device)


def make(scene: str = "single", seed: int = 0, resolution: int = 32, objects: str = "train",
         action_frame: str = "gripper", device: str = "cpu") -> GraspEnv:
    """One env (for single-env tools such as Gymnasium's env checker)."""
    return GraspEnv(scene, seed, resolution, objects, action_frame, device)


def eval_vec(scene: str = "single", episodes: int = 100, seed: int = 0, resolution: int = 32,
             objects: str = "train", action_frame: str = "gripper",
             device: str = "cpu") -> GraspVectorEnv:
    """grasplab's evaluation scenes: env i's first episode is evaluation episode i of
    ``grasplab eval --seed seed --episodes N`` (N >= i) with the same scene settings."""
    return GraspVectorEnv(scene, episodes, seed, resolution, objects, action_frame, device,
                          env_base=_native.eval_env_base())


def evaluate(policy: Callable[[dict[str, np.ndarray]], np.ndarray], episodes: int = 100,
             **scene: Any) -> dict[str, Any]:
    """Score ``policy`` (a batch of observations -> actions [N, 4]) on the first episode of
    each of ``episodes`` evaluation scenes, as grasplab scores its learners. Returns the
    grasp success rate with its 95% Wilson interval, and the mean episode length."""
    env = eval_vec(episodes=episodes, **scene)
    obs, _ = env.reset()
    done = np.zeros(episodes, bool)
    success = np.zeros(episodes, bool)
    length = np.zeros(episodes, np.int64)
    for _ in range(env.t_max):
        obs, _, term, trunc, info = env.step(policy(obs))
        ended = (term | trunc) & ~done
        length[~done] += 1
        success |= ended & info["success"]
        done |= ended
        if done.all():
            break
    k, n = int(success.sum()), episodes
    z = 1.959964
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return {
        "episodes": n,
        "successes": k,
        "gsr": p,
        "ci95": (max(0.0, centre - half), min(1.0, centre + half)),
        "mean_length": float(length.mean()),
    }


def rebuild_dataset(log: str | os.PathLike, out: str | os.PathLike,
                    force: bool = False) -> dict[str, Any]:
    """Remake a grasplab dataset in ``out`` from its action log (each trajectory's episode
    key and actions; ``grasplab dataset log-actions``), e.g. one of the paper's replay or
    DrQ-v2 datasets from ``results/datasets32*/<name>.actions.safetensors``. The simulator
    re-simulates every episode, and the result is accepted only if its manifest is the
    logged one byte for byte (else RuntimeError, and nothing is left in ``out``). An
    existing ``out`` is refused unless ``force``. Returns the trajectory and transition
    counts, the manifest's CRC-32 and the seconds taken."""
    r = json.loads(_native.rebuild_dataset(os.fspath(log), os.fspath(out), force))
    del r["command"]
    return r

