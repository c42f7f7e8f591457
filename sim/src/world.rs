//! The house rasterised onto a 10 cm grid: cell materials for the renderer, the occupancy grid
//! inflated by the agent's radius, collision-checked moves, and per-goal geodesic distance
//! fields (Dijkstra on 16-connected cells) that make `d(p)` an O(1) lookup.

use crate::action::{Action, Pose};
use crate::house::{Category, House, WallAxis, AGENT_RADIUS, CELL};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// What a grid cell holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    /// Floor of a room (index into `House::rooms`).
    Floor(u8),
    /// A doorway's opening; the room is the first of the door's two rooms.
    Door(u8),
    Wall,
    /// The wall cells at both ends of a doorway, drawn as a wooden frame.
    Frame,
}

/// A house ready for simulation: materials, occupancy and the object shapes.
#[derive(Clone, Debug)]
pub struct World {
    pub house: House,
    pub(crate) w: usize,
    pub(crate) h: usize,
    pub(crate) cells: Vec<Material>,
    /// `true` where the agent's centre may be.
    pub(crate) nav: Vec<bool>,
    /// `true` where an object stands (before inflation).
    pub(crate) occupied: Vec<bool>,
}

/// Geodesic distance (metres) from every navigable cell to one goal.
#[derive(Clone, Debug)]
pub struct DistanceField {
    w: usize,
    h: usize,
    dist: Vec<f32>,
    pub goal: (f32, f32),
}

/// 16-connected neighbourhood: king moves plus knight moves, which brings the grid metric
/// within about 3% of the Euclidean one (8-connectivity errs by up to 8%).
const NEIGHBOURS: [(i32, i32); 16] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
    (2, 1),
    (2, -1),
    (-2, 1),
    (-2, -1),
    (1, 2),
    (1, -2),
    (-1, 2),
    (-1, -2),
];

impl World {
    pub fn new(house: House) -> World {
        let (w, h) = (house.width as usize + 1, house.height as usize + 1);
        let mut cells = vec![Material::Wall; w * h];
        for (ri, r) in house.rooms.iter().enumerate() {
            for y in (r.y0 + 1) as usize..r.y1 as usize {
                for x in (r.x0 + 1) as usize..r.x1 as usize {
                    cells[y * w + x] = Material::Floor(ri as u8);
                }
            }
        }
        for d in &house.doors {
            let room = d.rooms[0] as u8;
            for t in d.from as i64 - 1..=d.to as i64 {
                let (x, y) = match d.axis {
                    WallAxis::Vertical => (d.line as i64, t),
                    WallAxis::Horizontal => (t, d.line as i64),
                };
                if x < 0 || y < 0 || x as usize >= w || y as usize >= h {
                    continue;
                }
                let i = y as usize * w + x as usize;
                let inside = t >= d.from as i64 && t < d.to as i64;
                if inside {
                    cells[i] = Material::Door(room);
                } else if cells[i] == Material::Wall {
                    cells[i] = Material::Frame;
                }
            }
        }
        let mut occupied = vec![false; w * h];
        for o in &house.objects {
            let (cx0, cy0) = (
                (o.x0 / CELL).floor() as usize,
                (o.y0 / CELL).floor() as usize,
            );
            let (cx1, cy1) = ((o.x1 / CELL).ceil() as usize, (o.y1 / CELL).ceil() as usize);
            let round = matches!(o.category, Category::Plant | Category::Lamp);
            let (ox, oy) = o.centre();
            let r = (o.x1 - o.x0) * 0.5;
            for y in cy0..cy1.min(h) {
                for x in cx0..cx1.min(w) {
                    let (px, py) = ((x as f32 + 0.5) * CELL, (y as f32 + 0.5) * CELL);
                    let inside = if round {
                        (px - ox).powi(2) + (py - oy).powi(2) <= r * r
                    } else {
                        px >= o.x0 && px <= o.x1 && py >= o.y0 && py <= o.y1
                    };
                    if inside {
                        occupied[y * w + x] = true;
                    }
                }
            }
        }
        let nav = inflate(w, h, &cells, &occupied);
        World {
            house,
            w,
            h,
            cells,
            nav,
            occupied,
        }
    }

    /// Grid size in cells.
    pub fn grid_size(&self) -> (usize, usize) {
        (self.w, self.h)
    }

    pub(crate) fn cell_of(&self, x: f32, y: f32) -> Option<usize> {
        let (cx, cy) = ((x / CELL).floor(), (y / CELL).floor());
        if cx < 0.0 || cy < 0.0 || cx >= self.w as f32 || cy >= self.h as f32 {
            return None;
        }
        Some(cy as usize * self.w + cx as usize)
    }

    pub fn material_at(&self, x: f32, y: f32) -> Material {
        self.cell_of(x, y)
            .map(|i| self.cells[i])
            .unwrap_or(Material::Wall)
    }

    /// Whether the agent's centre may stand at the point (walls and objects at least
    /// `AGENT_RADIUS` away).
    pub fn is_navigable(&self, x: f32, y: f32) -> bool {
        self.cell_of(x, y).map(|i| self.nav[i]).unwrap_or(false)
    }

    /// The room the point lies in (doorways count as no room).
    pub fn room_at(&self, x: f32, y: f32) -> Option<usize> {
        match self.material_at(x, y) {
            Material::Floor(r) => Some(r as usize),
            _ => None,
        }
    }

    /// Applies one action. Forward moves advance in 1 cm increments and stop at the last
    /// collision-free point (a move stops at contact); turns never collide.
    pub fn apply(&self, pose: Pose, action: Action) -> Pose {
        if action.is_turn() {
            return pose.turned(action.turn_deg());
        }
        let dist = action.forward_m();
        if dist == 0.0 {
            return pose;
        }
        let (dx, dy) = pose.dir();
        let steps = (dist / 0.01).round() as usize;
        let mut last = pose;
        for i in 1..=steps {
            let t = dist * i as f32 / steps as f32;
            let (x, y) = (pose.x + dx * t, pose.y + dy * t);
            if !self.is_navigable(x, y) {
                break;
            }
            last = Pose { x, y, ..pose };
        }
        last
    }

    /// Whether the straight segment between two points is navigable, sampled every 5 cm.
    pub fn segment_clear(&self, a: (f32, f32), b: (f32, f32)) -> bool {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = (len / 0.05).ceil().max(1.0) as usize;
        (0..=n).all(|i| {
            let t = i as f32 / n as f32;
            self.is_navigable(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t)
        })
    }

    /// Geodesic distance field to `goal`. The goal must be navigable.
    pub fn distance_field(&self, goal: (f32, f32)) -> DistanceField {
        let mut dist = vec![f32::INFINITY; self.w * self.h];
        let mut heap = BinaryHeap::new();
        if let Some(g) = self.nearest_navigable_cell(goal.0, goal.1) {
            let (gx, gy) = (
                ((g % self.w) as f32 + 0.5) * CELL,
                ((g / self.w) as f32 + 0.5) * CELL,
            );
            let d0 = ((gx - goal.0).powi(2) + (gy - goal.1).powi(2)).sqrt();
            dist[g] = d0;
            heap.push(Reverse((d0.to_bits(), g)));
        }
        let step: Vec<f32> = NEIGHBOURS
            .iter()
            .map(|&(dx, dy)| ((dx * dx + dy * dy) as f32).sqrt() * CELL)
            .collect();
        while let Some(Reverse((bits, i))) = heap.pop() {
            let d = f32::from_bits(bits);
            if d > dist[i] {
                continue;
            }
            let (x, y) = ((i % self.w) as i32, (i / self.w) as i32);
            for (k, &(dx, dy)) in NEIGHBOURS.iter().enumerate() {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= self.w as i32 || ny >= self.h as i32 {
                    continue;
                }
                let j = ny as usize * self.w + nx as usize;
                if !self.nav[j] {
                    continue;
                }
                // Diagonal and knight moves must not cut a corner.
                if k >= 4 && !self.corner_free(x, y, dx, dy) {
                    continue;
                }
                let nd = d + step[k];
                if nd < dist[j] {
                    dist[j] = nd;
                    heap.push(Reverse((nd.to_bits(), j)));
                }
            }
        }
        DistanceField {
            w: self.w,
            h: self.h,
            dist,
            goal,
        }
    }

    fn corner_free(&self, x: i32, y: i32, dx: i32, dy: i32) -> bool {
        let at = |cx: i32, cy: i32| self.nav[cy as usize * self.w + cx as usize];
        if dx.abs() == 1 && dy.abs() == 1 {
            at(x + dx, y) && at(x, y + dy)
        } else if dx.abs() == 2 {
            at(x + dx.signum(), y) && at(x + dx.signum(), y + dy)
        } else {
            at(x, y + dy.signum()) && at(x + dx, y + dy.signum())
        }
    }

    pub(crate) fn nearest_navigable_cell(&self, x: f32, y: f32) -> Option<usize> {
        let (cx, cy) = ((x / CELL).floor() as i64, (y / CELL).floor() as i64);
        for r in 0..6i64 {
            let mut best: Option<(f32, usize)> = None;
            for yy in cy - r..=cy + r {
                for xx in cx - r..=cx + r {
                    if xx < 0 || yy < 0 || xx >= self.w as i64 || yy >= self.h as i64 {
                        continue;
                    }
                    let i = yy as usize * self.w + xx as usize;
                    if self.nav[i] {
                        let d = (xx - cx).pow(2) + (yy - cy).pow(2);
                        if best.is_none_or(|(bd, _)| (d as f32) < bd) {
                            best = Some((d as f32, i));
                        }
                    }
                }
            }
            if let Some((_, i)) = best {
                return Some(i);
            }
        }
        None
    }

    /// Navigable cell centres of the connected free space around `seed`.
    pub(crate) fn component(&self, seed: usize) -> Vec<bool> {
        let mut seen = vec![false; self.w * self.h];
        if !self.nav[seed] {
            return seen;
        }
        let mut stack = vec![seed];
        seen[seed] = true;
        while let Some(i) = stack.pop() {
            let (x, y) = (i % self.w, i / self.w);
            let mut push = |j: usize| {
                if self.nav[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            };
            if x > 0 {
                push(i - 1);
            }
            if x + 1 < self.w {
                push(i + 1);
            }
            if y > 0 {
                push(i - self.w);
            }
            if y + 1 < self.h {
                push(i + self.w);
            }
        }
        seen
    }

    /// Whether the agent can walk through every doorway and reach every room.
    pub fn all_rooms_connected(house: &House) -> bool {
        let world = World::new(house.clone());
        let Some(first) = house.doors.first() else {
            return house.rooms.len() <= 1;
        };
        let (cx, cy) = first.centre();
        let Some(seed) = world.cell_of(cx, cy) else {
            return false;
        };
        let comp = world.component(seed);
        let doors_ok = house.doors.iter().all(|d| {
            let (x, y) = d.centre();
            world.cell_of(x, y).is_some_and(|i| comp[i])
        });
        let mut room_ok = vec![false; house.rooms.len()];
        for (i, &c) in comp.iter().enumerate() {
            if c {
                if let Material::Floor(r) = world.cells[i] {
                    room_ok[r as usize] = true;
                }
            }
        }
        doors_ok && room_ok.iter().all(|&b| b)
    }

    pub(crate) fn cell_centre(&self, i: usize) -> (f32, f32) {
        (
            ((i % self.w) as f32 + 0.5) * CELL,
            ((i / self.w) as f32 + 0.5) * CELL,
        )
    }
}

/// Navigable cells: free cells whose centre is at least `AGENT_RADIUS` from every blocked cell
/// (the distance to the blocked cell's square, not its centre).
fn inflate(w: usize, h: usize, cells: &[Material], occupied: &[bool]) -> Vec<bool> {
    let blocked = |i: usize| matches!(cells[i], Material::Wall | Material::Frame) || occupied[i];
    let reach = (AGENT_RADIUS / CELL).ceil() as i32 + 1;
    let mut stencil = Vec::new();
    for dy in -reach..=reach {
        for dx in -reach..=reach {
            let gx = ((dx.abs() as f32) - 0.5).max(0.0) * CELL;
            let gy = ((dy.abs() as f32) - 0.5).max(0.0) * CELL;
            if (gx * gx + gy * gy).sqrt() < AGENT_RADIUS {
                stencil.push((dx, dy));
            }
        }
    }
    let mut nav: Vec<bool> = (0..w * h).map(|i| !blocked(i)).collect();
    for y in 0..h as i32 {
        for x in 0..w as i32 {
            if !blocked(y as usize * w + x as usize) {
                continue;
            }
            for &(dx, dy) in &stencil {
                let (nx, ny) = (x + dx, y + dy);
                if nx >= 0 && ny >= 0 && nx < w as i32 && ny < h as i32 {
                    nav[ny as usize * w + nx as usize] = false;
                }
            }
        }
    }
    nav
}

impl DistanceField {
    fn index(&self, x: f32, y: f32) -> Option<usize> {
        let (cx, cy) = ((x / CELL).floor(), (y / CELL).floor());
        if cx < 0.0 || cy < 0.0 || cx >= self.w as f32 || cy >= self.h as f32 {
            return None;
        }
        Some(cy as usize * self.w + cx as usize)
    }

    /// Geodesic distance d(p) from the point to the goal, metres; infinite where the goal is
    /// unreachable. O(1). Points a hair inside an obstacle's margin (the renderer's camera can
    /// be, the agent cannot) read the nearest finite neighbour.
    pub fn distance(&self, x: f32, y: f32) -> f32 {
        let Some(i) = self.index(x, y) else {
            return f32::INFINITY;
        };
        let d = self.dist[i];
        if d.is_finite() {
            return d;
        }
        let (cx, cy) = ((i % self.w) as i32, (i / self.w) as i32);
        let mut best = f32::INFINITY;
        for &(dx, dy) in &NEIGHBOURS[..8] {
            let (nx, ny) = (cx + dx, cy + dy);
            if nx >= 0 && ny >= 0 && nx < self.w as i32 && ny < self.h as i32 {
                let v = self.dist[ny as usize * self.w + nx as usize];
                best = best.min(v + CELL * ((dx * dx + dy * dy) as f32).sqrt());
            }
        }
        best
    }

    /// Distance of a cell by index.
    pub(crate) fn at(&self, i: usize) -> f32 {
        self.dist[i]
    }
}
