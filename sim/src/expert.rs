//! The shortest-path expert: from any pose, the next of the 10 actions along the geodesic path
//! to the goal. DAgger labels off-path states with it, so it never assumes the agent is on the
//! reference path: it reads the distance field where the agent is and simulates its own moves.
//!
//! Rule: among the 24 headings reachable by 15-degree turns, and the three forward steps, find
//! the move that lowers the geodesic distance most (moves are simulated with collision, so a
//! blocked move shows no progress). Go forward if the current heading is within a small margin
//! of the best; otherwise turn towards the best heading (at most 45 degrees per action). The
//! margin favours the current heading, which keeps the expert from dithering between turns.

use crate::action::{Action, Pose};
use crate::world::{DistanceField, World};

/// The expert stops once the geodesic distance is at most this, metres (well within 1 m).
pub const STOP_DISTANCE: f32 = 0.5;
/// Progress (metres) the current heading may give up against the best heading.
const MARGIN: f32 = 0.05;
/// Smallest progress that counts as a step towards the goal, metres.
const MIN_PROGRESS: f32 = 0.02;

const FORWARD: [Action; 3] = [Action::Forward75, Action::Forward50, Action::Forward25];

/// The expert's next action from `pose`.
pub fn expert_action(world: &World, field: &DistanceField, pose: &Pose) -> Action {
    let d = field.distance(pose.x, pose.y);
    if d <= STOP_DISTANCE || !d.is_finite() {
        return Action::Stop;
    }
    // Best (progress, forward action) for the heading `k` turns of 15 degrees away.
    let best_forward = |k: i32| {
        let p = pose.turned(15.0 * k as f32);
        let mut best = (f32::NEG_INFINITY, Action::Forward25);
        for a in FORWARD {
            let q = world.apply(p, a);
            let progress = d - field.distance(q.x, q.y);
            if progress > best.0 + 1e-4 {
                best = (progress, a);
            }
        }
        best
    };
    let here = best_forward(0);
    // Candidates in order of increasing turn, so that ties go to the smaller turn.
    let mut best = (here.0, 0);
    for m in 1..=12 {
        for k in [m, -m] {
            if k == -12 {
                continue;
            }
            let (p, _) = best_forward(k);
            if p > best.0 + 1e-4 {
                best = (p, k);
            }
        }
    }
    if here.0 > MIN_PROGRESS && here.0 >= best.0 - MARGIN {
        return here.1;
    }
    if best.0 <= MIN_PROGRESS {
        // No straight move helps (a pocket the grid allows but the moves do not): a stop this
        // close still counts, otherwise keep turning to look for a way out.
        return if d < 1.0 {
            Action::Stop
        } else {
            Action::Left45
        };
    }
    match best.1 {
        k if k >= 3 => Action::Left45,
        2 => Action::Left30,
        1 => Action::Left15,
        -1 => Action::Right15,
        -2 => Action::Right30,
        _ => Action::Right45,
    }
}

/// Runs the expert from `start` until it stops or `max_steps` actions; returns the actions and
/// the pose after each of them.
pub fn expert_trajectory(
    world: &World,
    field: &DistanceField,
    start: Pose,
    max_steps: usize,
) -> (Vec<Action>, Vec<Pose>) {
    let mut pose = start;
    let (mut actions, mut poses) = (Vec::new(), Vec::new());
    while actions.len() < max_steps {
        let a = expert_action(world, field, &pose);
        pose = world.apply(pose, a);
        actions.push(a);
        poses.push(pose);
        if a == Action::Stop {
            break;
        }
    }
    (actions, poses)
}
