//! Variation factors of the simulated cell (TOTO §3.2/§3.4): target object, material, target
//! location, lighting, and a seed for the initial arm pose and particle placement.

use portal_protocol::Task;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Shape {
    /// Four walls.
    Square,
    /// Eight walls: a round-ish bowl.
    Octagon,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TargetObject {
    pub id: &'static str,
    pub shape: Shape,
    /// Inside width (apothem × 2 for octagons), metres.
    pub inner_width: f32,
    pub wall_height: f32,
    pub colour: [u8; 3],
    /// Held out of training data: used only for test conditions.
    pub held_out: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Material {
    pub id: &'static str,
    /// Particle radius, metres.
    pub radius: f32,
    /// kg/m³.
    pub density: f32,
    pub friction: f32,
    pub colour: [u8; 3],
    pub held_out: bool,
}

pub const TARGETS: [TargetObject; 5] = [
    TargetObject {
        id: "white-square-bowl",
        shape: Shape::Square,
        inner_width: 0.13,
        wall_height: 0.05,
        colour: [235, 235, 230],
        held_out: false,
    },
    TargetObject {
        id: "blue-round-bowl",
        shape: Shape::Octagon,
        inner_width: 0.14,
        wall_height: 0.05,
        colour: [60, 110, 200],
        held_out: false,
    },
    TargetObject {
        id: "green-deep-bowl",
        shape: Shape::Square,
        inner_width: 0.11,
        wall_height: 0.08,
        colour: [70, 160, 90],
        held_out: false,
    },
    TargetObject {
        id: "red-wide-bowl",
        shape: Shape::Octagon,
        inner_width: 0.16,
        wall_height: 0.04,
        colour: [200, 60, 50],
        held_out: true,
    },
    TargetObject {
        id: "yellow-small-bowl",
        shape: Shape::Square,
        inner_width: 0.10,
        wall_height: 0.05,
        colour: [230, 200, 60],
        held_out: true,
    },
];

pub const MATERIALS: [Material; 4] = [
    Material { id: "beans", radius: 0.0055, density: 750.0, friction: 0.6, colour: [120, 70, 40], held_out: false },
    Material { id: "rice", radius: 0.0045, density: 850.0, friction: 0.5, colour: [240, 240, 225], held_out: false },
    Material { id: "lentils", radius: 0.005, density: 800.0, friction: 0.7, colour: [220, 120, 40], held_out: false },
    Material { id: "pasta", radius: 0.0065, density: 450.0, friction: 0.4, colour: [240, 210, 110], held_out: true },
];

/// Where the target stands, from the robot's point of view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Location {
    FrontLeft,
    FrontCentre,
    FrontRight,
    BackLeft,
    BackCentre,
    BackRight,
}

impl Location {
    pub const ALL: [Location; 6] =
        [Location::FrontLeft, Location::FrontCentre, Location::FrontRight, Location::BackLeft, Location::BackCentre, Location::BackRight];

    pub fn as_str(self) -> &'static str {
        match self {
            Location::FrontLeft => "front-left",
            Location::FrontCentre => "front-centre",
            Location::FrontRight => "front-right",
            Location::BackLeft => "back-left",
            Location::BackCentre => "back-centre",
            Location::BackRight => "back-right",
        }
    }

    pub fn parse(s: &str) -> Option<Location> {
        Location::ALL.into_iter().find(|l| l.as_str() == s)
    }

    /// Table position (x forward, y left, metres from the robot base).
    pub fn position(self) -> (f32, f32) {
        let x = match self {
            Location::FrontLeft | Location::FrontCentre | Location::FrontRight => 0.42,
            _ => 0.60,
        };
        let y = match self {
            Location::FrontLeft | Location::BackLeft => 0.32,
            Location::FrontCentre | Location::BackCentre => 0.16,
            _ => 0.0,
        };
        (x, y)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Multiplies every colour (1.0 = nominal).
    pub intensity: f32,
    /// Direction the light comes from, degrees around the vertical axis.
    pub azimuth_deg: f32,
}

impl Default for Lighting {
    fn default() -> Self {
        Lighting { intensity: 1.0, azimuth_deg: 30.0 }
    }
}

/// One trial's conditions; the same conditions and seed give the same trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Conditions {
    pub task: Task,
    pub target: String,
    pub material: String,
    pub location: Location,
    pub lighting: Lighting,
    pub seed: u64,
}

impl Conditions {
    pub fn new(task: Task, target: &str, material: &str, location: Location, seed: u64) -> Self {
        Conditions { task, target: target.into(), material: material.into(), location, lighting: Lighting::default(), seed }
    }

    pub fn target_object(&self) -> Result<&'static TargetObject, String> {
        TARGETS.iter().find(|t| t.id == self.target).ok_or_else(|| format!("unknown target object {:?}", self.target))
    }

    pub fn material_spec(&self) -> Result<&'static Material, String> {
        MATERIALS.iter().find(|m| m.id == self.material).ok_or_else(|| format!("unknown material {:?}", self.material))
    }
}
