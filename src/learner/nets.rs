//! Network helpers every learner shares: the Polyak (soft) target update, eager parameter
//! initialisation, flattening a module's float tensors, and saving and loading networks,
//! optimiser states and typed checkpoint state. Kept apart from any one
//! algorithm, so QT-Opt, DrQ-v2 and DT import them from here and not from each other.

use crate::error::{Error, Result};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;
use std::path::Path;

/// Collects every float tensor of a module (parameters and BatchNorm running stats) in
/// visit order. Online and target networks have the same structure, so the k-th tensor of
/// one is the k-th of the other. (Matching by position, not by ParamId: a module loaded
/// from a checkpoint gets fresh ids for its BatchNorm running statistics.)
struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        let t = p.val();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}

/// target <- (1 - tau) target + tau online, tensor by tensor in visit order.
struct Polyak {
    src: std::vec::IntoIter<Tensor<1>>,
    tau: f32,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let s = self
            .src
            .next()
            .expect("online and target have the same structure");
        let tau = self.tau;
        p.map(|t| {
            let d = t.dims();
            t.mul_scalar(1.0 - tau).add(s.reshape(d).mul_scalar(tau))
        })
    }
}

/// [`soft_update`] for any module: `target` <- (1 - tau) `target` + tau `online`, float tensor
/// by float tensor in visit order (the two must share one architecture).
pub fn polyak<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut c = Collect(Vec::new());
    online.valid().visit(&mut c);
    target.map(&mut Polyak {
        src: c.0.into_iter(),
        tau,
    })
}

/// Draw every parameter's initial value now. burn initialises parameters lazily, at their
/// first use, from the device's one RNG; a learner calls this while it holds
/// [`super::INIT_LOCK`], so its initial weights depend on its seed only, not on what other
/// threads draw in between.
pub fn init_params<M: Module>(m: &M) {
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
}

/// All float tensors of any module, flattened, in visit order.
pub fn float_tensors<M: Module>(m: &M) -> Vec<Vec<f32>> {
    let mut c = Collect(Vec::new());
    m.valid().visit(&mut c);
    c.0.into_iter()
        .map(|v| v.into_data().try_into_vec::<f32>().unwrap_or_default())
        .collect()
}

// ------------------------------------------------------------ checkpoint I/O

/// A checkpoint's `state.json` (any learner's typed state).
pub fn read_state<T: serde::de::DeserializeOwned>(dir: &Path) -> Result<T> {
    read_json(&dir.join("state.json"))
}

/// A typed JSON file.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Config {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Save one network of a checkpoint as `dir/name`; `what` names it in errors.
pub fn save_net(dir: &Path, name: &str, what: &'static str, net: impl Module) -> Result<()> {
    net.save_file(dir.join(name))
        .map_err(|e| record_error(dir, "save", what, e))
}

/// Load `dir/name` (written by [`save_net`]) into `net`, a network of the same shapes.
pub fn load_net<M: Module>(dir: &Path, name: &str, what: &'static str, net: M) -> Result<M> {
    net.try_load_file(dir.join(name))
        .map_err(|e| record_error(dir, "load", what, e))
}

/// Save an optimiser's state as `dir/name`.
pub fn save_optim(
    dir: &Path,
    name: &str,
    what: &'static str,
    rec: burn::optim::OptimizerRecord,
) -> Result<()> {
    rec.save(dir.join(name))
        .map_err(|e| record_error(dir, "save", what, e))
}

/// Load an optimiser's state written by [`save_optim`].
pub fn load_optim(
    dir: &Path,
    name: &str,
    what: &'static str,
) -> Result<burn::optim::OptimizerRecord> {
    burn::optim::OptimizerRecord::load(dir.join(name))
        .map_err(|e| record_error(dir, "load", what, e))
}

/// burn's error saving or loading part `what` of the checkpoint in `dir`, as a sentence.
pub fn record_error(
    dir: &Path,
    action: &'static str,
    what: &'static str,
    e: burn::store::RecordError,
) -> Error {
    Error::Checkpoint {
        path: dir.to_path_buf(),
        action,
        what,
        message: e.to_string(),
    }
}

/// The values of one-element tensors (autodiff or plain), read to the host in one
/// transaction; NaN for any that cannot be read.
pub fn read_scalars(ts: Vec<burn::tensor::Tensor<1>>) -> Vec<f32> {
    let data = ts
        .into_iter()
        .fold(burn::tensor::Transaction::default(), |tr, t| {
            tr.register(t.detach().without_autodiff())
        })
        .execute();
    super::transfer::count_read(data.iter().map(|d| d.as_bytes().len()).sum());
    data.into_iter()
        .map(|d| {
            d.try_into_vec::<f32>()
                .ok()
                .and_then(|v| v.first().copied())
                .unwrap_or(f32::NAN)
        })
        .collect()
}
