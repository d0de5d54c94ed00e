//! Typed, documented simulator configuration (`configs/*.toml`, `[sim]` table).
//!
//! Every field has a default (the value in the doc comment), unknown keys are rejected,
//! and [`SimConfig::validate`] names the key and the allowed range of a bad value.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Which scene to simulate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Scene {
    /// One object in the bin.
    Single,
    /// `multi_objects` objects (default 5) in the bin.
    Multi,
}

/// Which object set of the catalogue (`assets/objects.toml`) to draw from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ObjectSet {
    Train,
    Test,
}

/// The frame in which an action's dx, dy are read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ActionFrame {
    /// dx, dy along the bin's x and y axes (dql_grasping, whose camera does not turn).
    World,
    /// dx along the finger axis (the image's columns), dy across it: the wrist camera turns
    /// with the gripper, so this frame is the one the image shows (egocentric).
    Gripper,
}

impl ActionFrame {
    /// The `SimParams::action_frame` code.
    pub fn code(self) -> u32 {
        match self {
            ActionFrame::World => 0,
            ActionFrame::Gripper => 1,
        }
    }
}

/// Simulator and camera constants. Units: metres, radians.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Scene kind. Default `single`.
    pub scene: Scene,
    /// Objects in a multi-object scene, 2..=8. Default 5 (as dql_grasping).
    pub multi_objects: u32,
    /// Object set. Default `train`.
    pub objects: ObjectSet,
    /// Episode step limit T_max, 1..=64. Default 15 (dql_grasping).
    pub t_max: u32,
    /// Metres per unit of dx, dy, dz, (0, 0.2]. Default 0.06 (dql_grasping).
    pub move_scale: f32,
    /// Radians per unit of dphi, (0, 1]. Default 0.25 (dql_grasping).
    pub rot_scale: f32,
    /// Fingertip height above the floor at the start of an episode, [0.1, 0.6]. Default 0.30.
    pub start_height: f32,
    /// The gripper closes when the fingertips are at or below this height, [0, start_height). Default 0.05.
    pub grasp_height: f32,
    /// Half side of the square bin floor, [0.1, 0.5]. Default 0.25.
    pub bin_half: f32,
    /// Bin wall height, [0, 0.5]. Default 0.12.
    pub wall_height: f32,
    /// Half side of the square spawn area, (0, bin_half). Default 0.15 (jitter 0.3 as dql_grasping).
    pub spawn_half: f32,
    /// Inner gap between the open fingers, [0.02, 0.2]. Default 0.085 (a Robotiq-85-like jaw).
    pub opening: f32,
    /// Finger radius (fingers are vertical cylinders), [0.002, 0.03]. Default 0.008.
    pub finger_radius: f32,
    /// Finger length below the palm, [0.01, 0.2]. Default 0.05.
    pub finger_length: f32,
    /// Half depth of the palm across the closing axis, [0.002, 0.05]. Default 0.015.
    pub palm_half_depth: f32,
    /// Probability that a geometrically good grasp slips, [0, 1]. Default 0.02.
    pub slip_prob: f32,
    /// The closing line must pass within this fraction of the object's half extent
    /// across the closing axis from its centre, (0, 1]. Default 0.5.
    pub center_tolerance: f32,
    /// The fingertips must reach this fraction of the object height below its top, [0, 1]. Default 0.3.
    pub depth_fraction: f32,
    /// Smallest object extent along the closing axis the jaw can hold, [0, opening). Default 0.01.
    pub min_width: f32,
    /// Camera height above the fingertips, [0.06, 0.5]. Default 0.15.
    pub camera_height: f32,
    /// Vertical = horizontal field of view of the square image in degrees, [20, 120]. Default 70.
    pub fov_deg: f32,
    /// Image side in pixels, 16..=256. Default 64.
    pub resolution: u32,
    /// Depth is stored as z-depth / depth_max clamped to [0, 1], (0, 10]. Default 1.0.
    pub depth_max: f32,
    /// Frame of an action's dx, dy: "world" or "gripper" (see [`ActionFrame`]). Default
    /// "gripper" (docs/explorations.md: AUGSRC 39.4 vs 33.1 in world, same data budget and seed).
    /// A dataset's manifest records it; one written before the key existed is "world".
    pub action_frame: ActionFrame,
    /// The gripper also closes when its palm comes to rest on an object (a contact switch),
    /// so an object taller than grasp_height + finger_length is grasped when the palm
    /// touches it instead of at t_max. Default true (docs/sim-model.md: the measured effect).
    /// A dataset spec written before the key existed reads as false.
    pub close_on_palm: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            scene: Scene::Single,
            multi_objects: 5,
            objects: ObjectSet::Train,
            t_max: 15,
            move_scale: 0.06,
            rot_scale: 0.25,
            start_height: 0.30,
            grasp_height: 0.05,
            bin_half: 0.25,
            wall_height: 0.12,
            spawn_half: 0.15,
            opening: 0.085,
            finger_radius: 0.008,
            finger_length: 0.05,
            palm_half_depth: 0.015,
            slip_prob: 0.02,
            center_tolerance: 0.5,
            depth_fraction: 0.3,
            min_width: 0.01,
            camera_height: 0.15,
            fov_deg: 70.0,
            resolution: 64,
            depth_max: 1.0,
            action_frame: ActionFrame::Gripper,
            close_on_palm: true,
        }
    }
}

/// The `[sim]` table recorded in a dataset spec or a run's `run.json`. A spec written before
/// `action_frame` existed was collected in the world frame, so a missing key reads as
/// "world" whatever today's default is.
pub fn sim_from_spec(v: &serde_json::Value) -> std::result::Result<SimConfig, String> {
    let mut v = v.clone();
    if let Some(m) = v.as_object_mut() {
        m.entry("action_frame")
            .or_insert_with(|| serde_json::Value::from("world"));
        m.entry("close_on_palm")
            .or_insert_with(|| serde_json::Value::from(false));
    }
    serde_json::from_value(v).map_err(|e| e.to_string())
}

/// A TOML error as one line that shows where: "line 2, `action_frame = "camera"`: unknown
/// variant ...". The line holds the key, so a bad value is named even where serde's message
/// names only the value.
pub fn toml_message(text: &str, e: &toml::de::Error) -> String {
    match e.span() {
        Some(sp) => {
            let start = sp.start.min(text.len());
            let line_no = text[..start].matches('\n').count() + 1;
            let line = text.lines().nth(line_no - 1).unwrap_or("").trim();
            format!("line {line_no}, `{line}`: {}", e.message())
        }
        None => e.message().to_string(),
    }
}

/// Most objects one env may hold (sizes the object buffer).
pub const MAX_OBJECTS: u32 = 8;

fn check_range_f(key: &str, v: f32, lo: f32, hi: f32, lo_open: bool, hi_open: bool) -> Result<()> {
    let ok = v.is_finite()
        && (if lo_open { v > lo } else { v >= lo })
        && (if hi_open { v < hi } else { v <= hi });
    if ok {
        Ok(())
    } else {
        let l = if lo_open { "(" } else { "[" };
        let r = if hi_open { ")" } else { "]" };
        Err(Error::invalid(key, v, &format!("{l}{lo}, {hi}{r}")))
    }
}

pub fn check_range_u(key: &str, v: u32, lo: u32, hi: u32) -> Result<()> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(Error::invalid(key, v, &format!("{lo}..={hi}")))
    }
}

impl SimConfig {
    /// Number of objects per env for the configured scene.
    pub fn n_objects(&self) -> u32 {
        match self.scene {
            Scene::Single => 1,
            Scene::Multi => self.multi_objects,
        }
    }

    /// Check every value; the error names the key and its allowed range.
    pub fn validate(&self) -> Result<()> {
        check_range_u("sim.multi_objects", self.multi_objects, 2, MAX_OBJECTS)?;
        check_range_u("sim.t_max", self.t_max, 1, 64)?;
        check_range_f("sim.move_scale", self.move_scale, 0.0, 0.2, true, false)?;
        check_range_f("sim.rot_scale", self.rot_scale, 0.0, 1.0, true, false)?;
        check_range_f(
            "sim.start_height",
            self.start_height,
            0.1,
            0.6,
            false,
            false,
        )?;
        check_range_f(
            "sim.grasp_height",
            self.grasp_height,
            0.0,
            self.start_height,
            false,
            true,
        )?;
        check_range_f("sim.bin_half", self.bin_half, 0.1, 0.5, false, false)?;
        check_range_f("sim.wall_height", self.wall_height, 0.0, 0.5, false, false)?;
        check_range_f(
            "sim.spawn_half",
            self.spawn_half,
            0.0,
            self.bin_half,
            true,
            true,
        )?;
        check_range_f("sim.opening", self.opening, 0.02, 0.2, false, false)?;
        check_range_f(
            "sim.finger_radius",
            self.finger_radius,
            0.002,
            0.03,
            false,
            false,
        )?;
        check_range_f(
            "sim.finger_length",
            self.finger_length,
            0.01,
            0.2,
            false,
            false,
        )?;
        check_range_f(
            "sim.palm_half_depth",
            self.palm_half_depth,
            0.002,
            0.05,
            false,
            false,
        )?;
        check_range_f("sim.slip_prob", self.slip_prob, 0.0, 1.0, false, false)?;
        check_range_f(
            "sim.center_tolerance",
            self.center_tolerance,
            0.0,
            1.0,
            true,
            false,
        )?;
        check_range_f(
            "sim.depth_fraction",
            self.depth_fraction,
            0.0,
            1.0,
            false,
            false,
        )?;
        check_range_f(
            "sim.min_width",
            self.min_width,
            0.0,
            self.opening,
            false,
            true,
        )?;
        check_range_f(
            "sim.camera_height",
            self.camera_height,
            0.06,
            0.5,
            false,
            false,
        )?;
        check_range_f("sim.fov_deg", self.fov_deg, 20.0, 120.0, false, false)?;
        check_range_u("sim.resolution", self.resolution, 16, 256)?;
        check_range_f("sim.depth_max", self.depth_max, 0.0, 10.0, true, false)?;
        Ok(())
    }
}
