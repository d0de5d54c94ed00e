//! `grasplab._native`: the batched simulator for Python. One `Sim` is N envs of one scene on
//! the CPU reference or the wgpu device, stepped with a batch of actions; observations come
//! back packed as grasplab's datasets pack them (RGB u8 [N, 3, H, W], depth u16 [N, H, W]),
//! as bytes that the Python side wraps in numpy arrays without a copy. The Gymnasium
//! vector env around it is `grasplab.GraspVectorEnv` (pysrc/grasplab/__init__.py).

use grasplab::config::{ActionFrame, ObjectSet, Scene, SimConfig};
use grasplab::gpu::GpuContext;
use grasplab::sim::pack::{Packer, pack_cpu};
use grasplab::sim::{AnySim, EVAL_ENV_BASE, PolicyKind, SimSetup};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::sync::Arc;

/// A grasplab error as a Python exception: bad input as ValueError, the rest RuntimeError.
fn py_err(e: grasplab::Error) -> PyErr {
    match e {
        grasplab::Error::InvalidValue { .. }
        | grasplab::Error::Config { .. }
        | grasplab::Error::DeviceLimit { .. } => PyValueError::new_err(e.to_string()),
        _ => PyRuntimeError::new_err(e.to_string()),
    }
}

/// One of a config enum's names (as in the TOML configs), or a ValueError naming them.
fn parse<T: serde::de::DeserializeOwned>(what: &str, v: &str, allowed: &str) -> PyResult<T> {
    serde_json::from_value(serde_json::Value::String(v.to_string()))
        .map_err(|_| PyValueError::new_err(format!("{what}: {v:?} is not one of {allowed}")))
}

/// N envs of one scene, stepped together.
#[pyclass(unsendable)]
struct Sim {
    setup: SimSetup,
    n: u32,
    ctx: Option<Arc<GpuContext>>,
    sim: AnySim,
    packer: Option<Packer>,
}

type Frames<'py> = (Bound<'py, PyBytes>, Bound<'py, PyBytes>);

impl Sim {
    fn pack<'py>(&self, py: Python<'py>, final_frames: bool) -> PyResult<Frames<'py>> {
        let hw = self.setup.sim.resolution.pow(2) as usize;
        let (rgb, depth) = match (&self.sim, &self.packer) {
            (AnySim::Gpu(g), Some(p)) => p.pack(g, final_frames).map_err(py_err)?,
            (AnySim::Cpu(c), _) => pack_cpu(
                if final_frames { &c.final_obs } else { &c.obs },
                self.n as usize,
                hw,
            ),
            _ => return Err(PyRuntimeError::new_err("no packer for the GPU simulator")),
        };
        Ok((
            PyBytes::new(py, &rgb),
            PyBytes::new(py, bytemuck::cast_slice(&depth)),
        ))
    }
}

#[pymethods]
impl Sim {
    /// `scene` "single" or "multi"; `objects` "train" or "test"; `action_frame` "gripper"
    /// or "world"; `device` "cpu" (the CPU reference) or "gpu" (wgpu: a hardware adapter, or
    /// a software one as fallback). `env_base`: the global id of env 0 (random streams are
    /// keyed by (seed, global env id, episode)); [`eval_env_base`] gives grasplab's
    /// evaluation scenes, as `grasplab eval` and every learner's evaluation use them.
    #[new]
    #[pyo3(signature = (scene, num_envs, seed, resolution, objects, action_frame, device, env_base=0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        scene: &str,
        num_envs: u32,
        seed: u64,
        resolution: u32,
        objects: &str,
        action_frame: &str,
        device: &str,
        env_base: u32,
    ) -> PyResult<Self> {
        let sim = SimConfig {
            scene: parse::<Scene>("scene", scene, "\"single\", \"multi\"")?,
            objects: parse::<ObjectSet>("objects", objects, "\"train\", \"test\"")?,
            action_frame: parse::<ActionFrame>(
                "action_frame",
                action_frame,
                "\"gripper\", \"world\"",
            )?,
            resolution,
            ..Default::default()
        };
        sim.validate().map_err(py_err)?;
        let ctx = match device {
            "cpu" => None,
            "gpu" => Some(Arc::new(GpuContext::new(None).map_err(py_err)?)),
            other => {
                return Err(PyValueError::new_err(format!(
                    "device: {other:?} is not one of \"cpu\", \"gpu\""
                )));
            }
        };
        let mut setup = SimSetup::new(sim, PolicyKind::Random, seed);
        setup.auto_reset = true;
        setup.render = true;
        setup.env_base = env_base;
        setup.validate(num_envs).map_err(py_err)?;
        let anysim = AnySim::new(&setup, num_envs, ctx.clone()).map_err(py_err)?;
        let packer = ctx.as_ref().map(|c| Packer::new(&c.device));
        Ok(Sim {
            setup,
            n: num_envs,
            ctx,
            sim: anysim,
            packer,
        })
    }

    #[getter]
    fn num_envs(&self) -> u32 {
        self.n
    }

    #[getter]
    fn resolution(&self) -> u32 {
        self.setup.sim.resolution
    }

    /// The episode length limit (steps).
    #[getter]
    fn t_max(&self) -> u32 {
        self.setup.sim.t_max
    }

    /// The device in words.
    #[getter]
    fn device(&self) -> String {
        self.ctx
            .as_ref()
            .map_or("cpu (reference simulator)".into(), |c| c.info.name.clone())
    }

    /// Start every env at episode 0 again (of `seed`, or of the seed it was made with);
    /// returns (rgb, depth) bytes.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Frames<'py>> {
        if let Some(s) = seed {
            self.setup.seed = s;
        }
        self.sim = AnySim::new(&self.setup, self.n, self.ctx.clone()).map_err(py_err)?;
        self.pack(py, false)
    }

    /// Step every env with `actions` (N x 4 little-endian float32 bytes, each in [-1, 1]).
    /// Returns (rgb, depth, reward f32, terminated u8, truncated u8, success u8, final_rgb,
    /// final_depth): an env whose episode ended starts its next one in the same step, and its
    /// last frame is in final_rgb / final_depth (empty bytes when no env ended).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &[u8],
    ) -> PyResult<(
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
        Bound<'py, PyBytes>,
    )> {
        let n = self.n as usize;
        if actions.len() != n * 16 {
            return Err(PyValueError::new_err(format!(
                "actions: {} bytes, expected {} ({n} envs x 4 float32)",
                actions.len(),
                n * 16
            )));
        }
        let a: Vec<[f32; 4]> = actions
            .chunks_exact(16)
            .map(|c| {
                let f = |k: usize| f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().expect("4"));
                [f(0), f(1), f(2), f(3)]
            })
            .collect();
        if let Some((i, _)) = a
            .iter()
            .enumerate()
            .find(|(_, v)| v.iter().any(|x| !x.is_finite()))
        {
            return Err(PyValueError::new_err(format!(
                "actions: env {i}'s action is not finite"
            )));
        }
        self.sim.step(&a);
        let info = self.sim.info().map_err(py_err)?;
        let reward: Vec<u8> = info.iter().flat_map(|i| i.reward.to_le_bytes()).collect();
        let term: Vec<u8> = info
            .iter()
            .map(|i| (i.done != 0 && i.truncated == 0) as u8)
            .collect();
        let trunc: Vec<u8> = info.iter().map(|i| (i.truncated != 0) as u8).collect();
        let success: Vec<u8> = info
            .iter()
            .map(|i| (i.done != 0 && i.success != 0) as u8)
            .collect();
        let (frgb, fdepth) = if info.iter().any(|i| i.done != 0) {
            self.pack(py, true)?
        } else {
            (PyBytes::new(py, &[]), PyBytes::new(py, &[]))
        };
        let (rgb, depth) = self.pack(py, false)?;
        Ok((
            rgb,
            depth,
            PyBytes::new(py, &reward),
            PyBytes::new(py, &term),
            PyBytes::new(py, &trunc),
            PyBytes::new(py, &success),
            frgb,
            fdepth,
        ))
    }
}

/// The global env id of grasplab's first evaluation scene.
#[pyfunction]
fn eval_env_base() -> u32 {
    EVAL_ENV_BASE
}

/// Re-simulate a dataset from its action log (`grasplab dataset log-actions`; the learned-
/// policy datasets' logs are committed under results/datasets32*/) into `out` on the CPU
/// reference, accepted only if its manifest is the logged one byte for byte. Returns what
/// `grasplab dataset rebuild --json` prints, as JSON text.
#[pyfunction]
#[pyo3(signature = (log, out, force=false))]
fn rebuild_dataset(
    py: Python<'_>,
    log: std::path::PathBuf,
    out: std::path::PathBuf,
    force: bool,
) -> PyResult<String> {
    let r = py
        .detach(|| {
            let l = grasplab::action_log::ActionLog::load(&log)?;
            grasplab::action_log::rebuild(&l, &out, 4096, force, false)
        })
        .map_err(py_err)?;
    Ok(serde_json::to_string(&r).expect("json"))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_function(wrap_pyfunction!(eval_env_base, m)?)?;
    m.add_function(wrap_pyfunction!(rebuild_dataset, m)?)?;
    m.add("VERSION", env!("CARGO_PKG_VERSION"))?;
    m.add("COMMIT", env!("GRASPLAB_BUILD_COMMIT"))?;
    Ok(())
}
