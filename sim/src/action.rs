//! The 10 VLN-CE actions of METHOD.md and the agent's continuous pose.

use serde::{Deserialize, Serialize};
use std::f32::consts::PI;
use std::fmt;

/// One of exactly the 10 actions of METHOD.md ("The task").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    #[serde(rename = "forward_25")]
    Forward25,
    #[serde(rename = "forward_50")]
    Forward50,
    #[serde(rename = "forward_75")]
    Forward75,
    #[serde(rename = "left_15")]
    Left15,
    #[serde(rename = "left_30")]
    Left30,
    #[serde(rename = "left_45")]
    Left45,
    #[serde(rename = "right_15")]
    Right15,
    #[serde(rename = "right_30")]
    Right30,
    #[serde(rename = "right_45")]
    Right45,
    Stop,
}

impl Action {
    /// All actions, in their canonical index order (the order of the runtime's action tokens).
    pub const ALL: [Action; 10] = [
        Action::Forward25,
        Action::Forward50,
        Action::Forward75,
        Action::Left15,
        Action::Left30,
        Action::Left45,
        Action::Right15,
        Action::Right30,
        Action::Right45,
        Action::Stop,
    ];

    /// Canonical index in `Action::ALL`.
    pub fn index(self) -> usize {
        Action::ALL.iter().position(|a| *a == self).unwrap_or(9)
    }

    /// The action at `index` in `Action::ALL`, if any.
    pub fn from_index(index: usize) -> Option<Action> {
        Action::ALL.get(index).copied()
    }

    /// The action's name as it appears in files and over HTTP, e.g. `forward_75`.
    pub fn name(self) -> &'static str {
        match self {
            Action::Forward25 => "forward_25",
            Action::Forward50 => "forward_50",
            Action::Forward75 => "forward_75",
            Action::Left15 => "left_15",
            Action::Left30 => "left_30",
            Action::Left45 => "left_45",
            Action::Right15 => "right_15",
            Action::Right30 => "right_30",
            Action::Right45 => "right_45",
            Action::Stop => "stop",
        }
    }

    /// Parses a name produced by [`Action::name`].
    pub fn from_name(name: &str) -> Option<Action> {
        Action::ALL.iter().copied().find(|a| a.name() == name)
    }

    /// Metres moved along the heading (0 for turns and stop).
    pub fn forward_m(self) -> f32 {
        match self {
            Action::Forward25 => 0.25,
            Action::Forward50 => 0.50,
            Action::Forward75 => 0.75,
            _ => 0.0,
        }
    }

    /// Degrees turned, counter-clockwise (left) positive.
    pub fn turn_deg(self) -> f32 {
        match self {
            Action::Left15 => 15.0,
            Action::Left30 => 30.0,
            Action::Left45 => 45.0,
            Action::Right15 => -15.0,
            Action::Right30 => -30.0,
            Action::Right45 => -45.0,
            _ => 0.0,
        }
    }

    pub fn is_forward(self) -> bool {
        self.forward_m() > 0.0
    }

    pub fn is_turn(self) -> bool {
        self.turn_deg() != 0.0
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Action {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Action::from_name(s).ok_or_else(|| {
            let names: Vec<&str> = Action::ALL.iter().map(|a| a.name()).collect();
            format!(
                "unknown action `{s}` (expected one of {})",
                names.join(", ")
            )
        })
    }
}

/// Continuous agent pose on the floor plane: metres, and heading in radians counter-clockwise
/// from +x, kept in (-pi, pi].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
}

impl Pose {
    pub fn new(x: f32, y: f32, heading: f32) -> Pose {
        Pose {
            x,
            y,
            heading: wrap_angle(heading),
        }
    }

    /// Unit vector of the heading.
    pub fn dir(&self) -> (f32, f32) {
        (self.heading.cos(), self.heading.sin())
    }

    pub fn turned(&self, deg: f32) -> Pose {
        Pose::new(self.x, self.y, self.heading + deg.to_radians())
    }

    pub fn dist(&self, other: &Pose) -> f32 {
        ((self.x - other.x).powi(2) + (self.y - other.y).powi(2)).sqrt()
    }
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// Converts a heading (CCW from +x on our floor plane) into the Habitat/R2R-CE rotation
/// quaternion `[x, y, z, w]` about the y axis. Our floor point (x, y) is Habitat's (x, 0, -y);
/// Habitat's agent looks along -z at identity, so the yaw is `heading - pi/2`.
pub fn heading_to_quaternion(heading: f32) -> [f32; 4] {
    let yaw = heading - PI / 2.0;
    [0.0, (yaw / 2.0).sin(), 0.0, (yaw / 2.0).cos()]
}

/// Inverse of [`heading_to_quaternion`]; `None` when the quaternion is not a unit rotation
/// about the y axis.
pub fn quaternion_to_heading(q: [f32; 4]) -> Option<f32> {
    let norm = (q.iter().map(|v| v * v).sum::<f32>()).sqrt();
    if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 || q[0].abs() > 1e-3 || q[2].abs() > 1e-3 {
        return None;
    }
    let yaw = 2.0 * q[1].atan2(q[3]);
    Some(wrap_angle(yaw + PI / 2.0))
}

/// Floor point to Habitat's `[x, y, z]` (y up, floor at 0).
pub fn to_habitat(x: f32, y: f32) -> [f32; 3] {
    [x, 0.0, -y]
}

/// Habitat's `[x, y, z]` to our floor point.
pub fn from_habitat(p: [f32; 3]) -> (f32, f32) {
    (p[0], -p[2])
}
