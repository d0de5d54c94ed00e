//! The one config file. Every command reads the same schema and uses the tables it needs:
//!
//! - `[sim]` ([`SimConfig`]): the simulator, for every command that simulates or renders;
//! - `[policy]` ([`PolicyConfig`]): the behaviour policies' constants;
//! - `[train]`, `[qnet]`, `[cem]`, `[pso]`, `[act]` ([`TrainFile`]): the learner, for `train`,
//!   `bench act`, `bench train`, the quickstart and experiment variants;
//! - `[drqv2]` ([`DrqV2Config`]): the DrQ-v2 baseline, for `drqv2 train`;
//! - `[dt]` ([`DtConfig`]): the Decision Transformer baseline, for `dt train`.
//!
//! Every table and key has a documented default, unknown keys are rejected with the line
//! quoted, and [`Config::validate`] names the key and allowed range of a bad value. A run's
//! saved `config.toml` (its learner tables) is itself a valid config file. This module sits
//! above the simulator and the learner (sim <- dataset <- learner <- settings/commands).

use crate::config::{SimConfig, toml_message};
use crate::error::{Error, Result};
use crate::learner::drqv2::DrqV2Config;
use crate::learner::dt::DtConfig;
use crate::learner::maximizer::{CemConfig, PsoConfig};
use crate::learner::qnet::QNetConfig;
use crate::learner::qtopt::{ActConfig, TrainConfig, TrainFile};
use crate::sim::PolicyConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A whole config file (`configs/*.toml`); every table optional.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub sim: SimConfig,
    pub policy: PolicyConfig,
    pub train: TrainConfig,
    pub qnet: QNetConfig,
    pub cem: CemConfig,
    pub pso: PsoConfig,
    pub act: ActConfig,
    pub drqv2: DrqV2Config,
    pub dt: DtConfig,
}

impl Config {
    /// Read and validate a TOML config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Parse and validate `text` (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let cfg: Config = toml::from_str(text).map_err(|e| Error::Config {
            path: path.to_path_buf(),
            message: toml_message(text, &e),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config of file `path` (or the defaults) with `--set table.key=value` overrides on
    /// top, validated like the file: an unknown table or key, or a bad value, is an error
    /// that names the override. A value is read as TOML (`3`, `0.5`, `true`, `[4, 4]`,
    /// `"pso"`), else as a bare string (`sim.scene=multi`).
    pub fn load_with(path: Option<&Path>, sets: &[String]) -> Result<Self> {
        if sets.is_empty() {
            return match path {
                Some(p) => Self::load(p),
                None => Ok(Config::default()),
            };
        }
        let (text, name) = match path {
            Some(p) => (
                std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?,
                p.to_path_buf(),
            ),
            None => (String::new(), "(defaults)".into()),
        };
        let mut t: toml::Table = toml::from_str(&text).map_err(|e| Error::Config {
            path: name.clone(),
            message: toml_message(&text, &e),
        })?;
        for set in sets {
            apply_set(&mut t, set)?;
        }
        let cfg: Config = toml::Value::Table(t)
            .try_into()
            .map_err(|e: toml::de::Error| Error::Config {
                path: name.clone(),
                message: format!("with --set {}: {}", sets.join(" --set "), e.message()),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Every table's checks.
    pub fn validate(&self) -> Result<()> {
        self.sim.validate()?;
        self.policy.validate()?;
        self.drqv2.validate()?;
        self.dt.validate()?;
        self.learner().validate()
    }

    /// The learner's tables.
    pub fn learner(&self) -> TrainFile {
        TrainFile {
            train: self.train.clone(),
            qnet: self.qnet.clone(),
            cem: self.cem.clone(),
            pso: self.pso.clone(),
            act: self.act,
        }
    }

    /// The resolved config as TOML (saved next to every output).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

/// One `--set table.key=value` into the config's table.
fn apply_set(t: &mut toml::Table, set: &str) -> Result<()> {
    let bad = |why: &str| Error::Other(format!("--set {set}: {why}"));
    let (key, value) = set
        .split_once('=')
        .ok_or_else(|| bad("expected table.key=value"))?;
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.len() < 2 || path.iter().any(|p| p.is_empty()) {
        return Err(bad("the key must name a table and a key, e.g. sim.t_max"));
    }
    let value = value.trim();
    let v = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut m| m.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut cur = t;
    for p in &path[..path.len() - 1] {
        let e = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = e
            .as_table_mut()
            .ok_or_else(|| bad(&format!("`{p}` is not a table")))?;
    }
    cur.insert(path[path.len() - 1].to_string(), v);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{ActionFrame, sim_from_spec};

    #[test]
    fn defaults_validate() {
        Config::default().validate().unwrap();
    }

    #[test]
    fn unknown_key_is_named() {
        let e = Config::parse("[sim]\nresolutoin = 64\n", Path::new("x.toml")).unwrap_err();
        assert!(e.to_string().contains("resolutoin"), "{e}");
        let e = Config::parse("[trian]\nlr = 1e-3\n", Path::new("x.toml")).unwrap_err();
        assert!(e.to_string().contains("trian"), "{e}");
    }

    #[test]
    fn bad_value_names_key_and_range() {
        let e = Config::parse("[sim]\nresolution = 8\n", Path::new("x.toml")).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("sim.resolution") && s.contains("16..=256"),
            "{s}"
        );
        let e = Config::parse("[train]\ngamma = 1.5\n", Path::new("x.toml")).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("train.gamma") && s.contains("[0, 1)"), "{s}");
        let e = Config::parse("[act]\niterations = 0\n", Path::new("x.toml")).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("act.iterations") && s.contains("1..=64"), "{s}");
        let e = Config::parse(
            "[act]\npopulation = 5\n[train]\nmaximizer = \"cem\"\n",
            Path::new("x"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("more than cem.elites"), "{e}");
    }

    #[test]
    fn one_file_serves_every_command() {
        // a learner file and a simulator file are both configs; tables not given default
        let c = Config::parse(
            "[sim]\nresolution = 32\n[train]\nlr = 1e-3\n[pso]\nparticles = 12\n",
            Path::new("x"),
        )
        .unwrap();
        assert_eq!(c.sim.resolution, 32);
        assert_eq!(c.learner().train.lr, 1e-3);
        assert_eq!(c.learner().pso.particles, 12);
        assert_eq!(c.policy, PolicyConfig::default());
        // every shipped config parses as one Config
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                Config::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                n += 1;
            }
        }
        assert!(n >= 3, "{n} configs in {}", dir.display());
    }

    #[test]
    fn action_frame_is_checked_and_old_specs_read_as_world() {
        let c = Config::parse("[sim]\naction_frame = \"gripper\"\n", Path::new("x")).unwrap();
        assert_eq!(c.sim.action_frame, ActionFrame::Gripper);
        let e = Config::parse("[sim]\naction_frame = \"camera\"\n", Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("action_frame") && e.contains("world") && e.contains("gripper"),
            "{e}"
        );
        let mut v = serde_json::to_value(SimConfig {
            action_frame: ActionFrame::Gripper,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(
            sim_from_spec(&v).unwrap().action_frame,
            ActionFrame::Gripper
        );
        v.as_object_mut().unwrap().remove("action_frame");
        assert_eq!(sim_from_spec(&v).unwrap().action_frame, ActionFrame::World);
    }

    #[test]
    fn round_trip() {
        let mut c = Config::default();
        c.train.lr = 5e-4;
        c.sim.resolution = 48;
        let back = Config::parse(&c.to_toml(), Path::new("x")).unwrap();
        assert_eq!(c, back);
    }
}
