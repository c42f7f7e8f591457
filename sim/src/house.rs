//! Procedural multi-room houses: a seeded binary-space-partition floor plan, doorways on shared
//! walls, per-room colours and textures, and coloured landmark objects placed where
//! instructions can refer to them.

use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Side of one grid cell in metres (the occupancy grid, the geodesic and the walls share it).
pub const CELL: f32 = 0.1;
/// Height of walls and ceiling, metres.
pub const CEILING_HEIGHT: f32 = 2.6;
/// Camera height above the floor, metres (VLN-CE's R2R-CE setting).
pub const CAMERA_HEIGHT: f32 = 1.25;
/// Agent radius used for collision and for the geodesic distance, metres.
pub const AGENT_RADIUS: f32 = 0.18;
/// Width of a doorway, cells.
const DOOR_CELLS: u32 = 10;
/// Smallest room side including one wall, cells (2.7 m of floor).
const MIN_ROOM: u32 = 28;

pub type Rgb = [u8; 3];

/// Room types; each house uses a kind at most once so that "the kitchen" is unambiguous.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomKind {
    Bedroom,
    Kitchen,
    LivingRoom,
    Bathroom,
    Hallway,
    Office,
    DiningRoom,
    LaundryRoom,
    Library,
    Gym,
}

impl RoomKind {
    pub const ALL: [RoomKind; 10] = [
        RoomKind::Bedroom,
        RoomKind::Kitchen,
        RoomKind::LivingRoom,
        RoomKind::Bathroom,
        RoomKind::Hallway,
        RoomKind::Office,
        RoomKind::DiningRoom,
        RoomKind::LaundryRoom,
        RoomKind::Library,
        RoomKind::Gym,
    ];

    pub fn name(self) -> &'static str {
        match self {
            RoomKind::Bedroom => "bedroom",
            RoomKind::Kitchen => "kitchen",
            RoomKind::LivingRoom => "living room",
            RoomKind::Bathroom => "bathroom",
            RoomKind::Hallway => "hallway",
            RoomKind::Office => "office",
            RoomKind::DiningRoom => "dining room",
            RoomKind::LaundryRoom => "laundry room",
            RoomKind::Library => "library",
            RoomKind::Gym => "gym",
        }
    }

    /// Names an instruction may use for this kind (the first is the canonical one).
    pub fn synonyms(self) -> &'static [&'static str] {
        match self {
            RoomKind::Bedroom => &["bedroom", "sleeping room", "guest bedroom"],
            RoomKind::Kitchen => &["kitchen", "kitchen area"],
            RoomKind::LivingRoom => &["living room", "lounge", "family room", "sitting room"],
            RoomKind::Bathroom => &["bathroom", "restroom", "washroom"],
            RoomKind::Hallway => &["hallway", "hall", "corridor"],
            RoomKind::Office => &["office", "study", "work room"],
            RoomKind::DiningRoom => &["dining room", "dining area"],
            RoomKind::LaundryRoom => &["laundry room", "utility room"],
            RoomKind::Library => &["library", "reading room"],
            RoomKind::Gym => &["gym", "exercise room", "workout room"],
        }
    }

    /// Landmark categories that furnish this kind of room.
    pub fn furniture(self) -> &'static [Category] {
        use Category::*;
        match self {
            RoomKind::Bedroom => &[Bed, Wardrobe, Lamp, Desk, Plant, Chair],
            RoomKind::Kitchen => &[Fridge, Oven, Table, Sink, Chair, Plant],
            RoomKind::LivingRoom => &[Sofa, Tv, Armchair, Plant, Piano, Lamp, Shelf],
            RoomKind::Bathroom => &[Toilet, Sink, Bathtub, Plant],
            RoomKind::Hallway => &[Plant, Stairs, Shelf, Lamp],
            RoomKind::Office => &[Desk, Shelf, Chair, Plant, Lamp],
            RoomKind::DiningRoom => &[Table, Chair, Shelf, Plant, Piano],
            RoomKind::LaundryRoom => &[Washer, Sink, Shelf],
            RoomKind::Library => &[Shelf, Armchair, Desk, Lamp, Plant],
            RoomKind::Gym => &[Treadmill, Shelf, Plant, Tv],
        }
    }
}

/// Landmark categories (METHOD.md asks for at least 12; there are 20).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Category {
    Sofa,
    Table,
    Bed,
    Plant,
    Fridge,
    Tv,
    Shelf,
    Stairs,
    Chair,
    Lamp,
    Toilet,
    Sink,
    Bathtub,
    Desk,
    Wardrobe,
    Oven,
    Piano,
    Armchair,
    Washer,
    Treadmill,
}

impl Category {
    pub const ALL: [Category; 20] = [
        Category::Sofa,
        Category::Table,
        Category::Bed,
        Category::Plant,
        Category::Fridge,
        Category::Tv,
        Category::Shelf,
        Category::Stairs,
        Category::Chair,
        Category::Lamp,
        Category::Toilet,
        Category::Sink,
        Category::Bathtub,
        Category::Desk,
        Category::Wardrobe,
        Category::Oven,
        Category::Piano,
        Category::Armchair,
        Category::Washer,
        Category::Treadmill,
    ];

    pub fn name(self) -> &'static str {
        self.synonyms()[0]
    }

    pub fn synonyms(self) -> &'static [&'static str] {
        use Category::*;
        match self {
            Sofa => &["sofa", "couch"],
            Table => &["table"],
            Bed => &["bed"],
            Plant => &["plant", "potted plant"],
            Fridge => &["fridge", "refrigerator"],
            Tv => &["tv", "television"],
            Shelf => &["shelf", "bookshelf", "shelving unit"],
            Stairs => &["stairs", "staircase"],
            Chair => &["chair"],
            Lamp => &["lamp", "floor lamp"],
            Toilet => &["toilet"],
            Sink => &["sink", "basin"],
            Bathtub => &["bathtub", "tub"],
            Desk => &["desk"],
            Wardrobe => &["wardrobe", "closet"],
            Oven => &["oven", "stove"],
            Piano => &["piano"],
            Armchair => &["armchair"],
            Washer => &["washing machine", "washer"],
            Treadmill => &["treadmill"],
        }
    }

    /// Footprint (width along the wall, depth into the room) in metres, and whether it stands
    /// against a wall.
    fn footprint(self) -> (f32, f32, bool) {
        use Category::*;
        match self {
            Sofa => (2.0, 0.9, true),
            Table => (1.2, 0.8, false),
            Bed => (1.6, 2.0, true),
            Plant => (0.6, 0.6, false),
            Fridge => (0.8, 0.7, true),
            Tv => (1.3, 0.4, true),
            Shelf => (1.2, 0.4, true),
            Stairs => (1.0, 2.1, true),
            Chair => (0.5, 0.5, false),
            Lamp => (0.4, 0.4, false),
            Toilet => (0.5, 0.7, true),
            Sink => (0.7, 0.5, true),
            Bathtub => (0.8, 1.7, true),
            Desk => (1.3, 0.65, true),
            Wardrobe => (1.3, 0.6, true),
            Oven => (0.7, 0.65, true),
            Piano => (1.5, 0.6, true),
            Armchair => (0.85, 0.85, false),
            Washer => (0.65, 0.65, true),
            Treadmill => (0.8, 1.8, true),
        }
    }
}

/// Colour names instructions use for landmarks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Colour {
    Red,
    Green,
    Blue,
    Yellow,
    White,
    Black,
    Brown,
    Orange,
    Purple,
    Gray,
    Pink,
    Teal,
}

impl Colour {
    pub const ALL: [Colour; 12] = [
        Colour::Red,
        Colour::Green,
        Colour::Blue,
        Colour::Yellow,
        Colour::White,
        Colour::Black,
        Colour::Brown,
        Colour::Orange,
        Colour::Purple,
        Colour::Gray,
        Colour::Pink,
        Colour::Teal,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
            Colour::Yellow => "yellow",
            Colour::White => "white",
            Colour::Black => "black",
            Colour::Brown => "brown",
            Colour::Orange => "orange",
            Colour::Purple => "purple",
            Colour::Gray => "gray",
            Colour::Pink => "pink",
            Colour::Teal => "teal",
        }
    }

    pub fn rgb(self) -> Rgb {
        match self {
            Colour::Red => [200, 30, 35],
            Colour::Green => [40, 150, 45],
            Colour::Blue => [35, 70, 200],
            Colour::Yellow => [235, 205, 40],
            Colour::White => [238, 238, 232],
            Colour::Black => [28, 28, 30],
            Colour::Brown => [120, 72, 36],
            Colour::Orange => [240, 125, 25],
            Colour::Purple => [120, 45, 160],
            Colour::Gray => [125, 125, 128],
            Colour::Pink => [240, 130, 180],
            Colour::Teal => [20, 150, 150],
        }
    }
}

/// Floor textures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FloorPattern {
    Tiles,
    Planks,
    Carpet,
}

/// Wall textures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WallPattern {
    Plain,
    Stripes,
    Wainscot,
}

/// A rectangular room. `x0..=x1`, `y0..=y1` are the cell lines of its walls; the floor is the
/// cells strictly inside.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Room {
    pub kind: RoomKind,
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
    pub wall_rgb: Rgb,
    pub floor_rgb: Rgb,
    pub floor_pattern: FloorPattern,
    pub wall_pattern: WallPattern,
}

impl Room {
    /// Centre of the room's floor, metres.
    pub fn centre(&self) -> (f32, f32) {
        (
            (self.x0 + self.x1 + 1) as f32 * 0.5 * CELL,
            (self.y0 + self.y1 + 1) as f32 * 0.5 * CELL,
        )
    }

    /// Floor extent in metres: (x0, y0, x1, y1) of the free area inside the walls.
    pub fn floor_rect(&self) -> (f32, f32, f32, f32) {
        (
            (self.x0 + 1) as f32 * CELL,
            (self.y0 + 1) as f32 * CELL,
            self.x1 as f32 * CELL,
            self.y1 as f32 * CELL,
        )
    }
}

/// Orientation of a wall line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WallAxis {
    /// The wall is the vertical line x = `line` (cells); the gap runs along y.
    Vertical,
    /// The wall is the horizontal line y = `line`; the gap runs along x.
    Horizontal,
}

/// A doorway: a gap of cells `from..to` in the wall `line` shared by two rooms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Door {
    pub rooms: [usize; 2],
    pub axis: WallAxis,
    pub line: u32,
    pub from: u32,
    pub to: u32,
}

impl Door {
    /// Centre of the doorway, metres.
    pub fn centre(&self) -> (f32, f32) {
        let along = (self.from + self.to) as f32 * 0.5 * CELL;
        let across = (self.line as f32 + 0.5) * CELL;
        match self.axis {
            WallAxis::Vertical => (across, along),
            WallAxis::Horizontal => (along, across),
        }
    }
}

/// A landmark object with an axis-aligned footprint in metres; `facing` is the direction its
/// front points to (0: +x, 1: +y, 2: -x, 3: -y).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub category: Category,
    pub colour: Colour,
    pub room: usize,
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
    pub facing: u8,
}

impl Object {
    pub fn centre(&self) -> (f32, f32) {
        ((self.x0 + self.x1) * 0.5, (self.y0 + self.y1) * 0.5)
    }

    /// "red table".
    pub fn label(&self) -> String {
        format!("{} {}", self.colour.name(), self.category.name())
    }

    /// Euclidean distance from a point to the footprint (0 inside).
    pub fn distance_to(&self, x: f32, y: f32) -> f32 {
        let dx = (self.x0 - x).max(0.0).max(x - self.x1);
        let dy = (self.y0 - y).max(0.0).max(y - self.y1);
        (dx * dx + dy * dy).sqrt()
    }
}

/// A house: the scene of a set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct House {
    pub id: String,
    pub seed: u64,
    /// Extent in cells; the outer walls are the lines 0 and `width` (resp. `height`).
    pub width: u32,
    pub height: u32,
    pub ceiling_rgb: Rgb,
    pub rooms: Vec<Room>,
    pub doors: Vec<Door>,
    pub objects: Vec<Object>,
}

#[derive(Clone, Copy)]
struct Rect {
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
}

const WALL_PALETTE: [Rgb; 12] = [
    [226, 214, 186],
    [186, 206, 228],
    [196, 222, 190],
    [232, 186, 170],
    [206, 192, 226],
    [214, 214, 214],
    [240, 232, 200],
    [176, 224, 214],
    [240, 204, 170],
    [168, 196, 236],
    [228, 200, 212],
    [200, 200, 170],
];

const FLOOR_PALETTE: [Rgb; 10] = [
    [150, 105, 65],
    [185, 150, 105],
    [110, 80, 55],
    [170, 170, 165],
    [95, 100, 115],
    [200, 190, 170],
    [130, 60, 55],
    [70, 95, 80],
    [160, 140, 120],
    [205, 205, 200],
];

/// How a room of a kind looks, so that one frame of a wall tells the kind as a kitchen or a
/// bathroom does in a real home: a wall colour of its own (each room varies it by a few
/// levels), a wall texture, a floor texture and one of two floor colours (`FLOOR_PALETTE`
/// indices).
struct Look {
    wall: Rgb,
    wall_pattern: WallPattern,
    floor_pattern: FloorPattern,
    floors: [usize; 2],
}

fn look(kind: RoomKind) -> Look {
    let l = |wall, wall_pattern, floor_pattern, floors| Look {
        wall,
        wall_pattern,
        floor_pattern,
        floors,
    };
    use FloorPattern as F;
    use WallPattern as W;
    match kind {
        RoomKind::Bedroom => l([205, 190, 230], W::Wainscot, F::Carpet, [6, 4]),
        RoomKind::Kitchen => l([240, 228, 160], W::Plain, F::Tiles, [9, 3]),
        RoomKind::LivingRoom => l([240, 196, 150], W::Stripes, F::Planks, [0, 1]),
        RoomKind::Bathroom => l([160, 225, 225], W::Plain, F::Tiles, [9, 5]),
        RoomKind::Hallway => l([210, 210, 210], W::Plain, F::Planks, [2, 8]),
        RoomKind::Office => l([165, 190, 235], W::Stripes, F::Carpet, [4, 7]),
        RoomKind::DiningRoom => l([230, 165, 155], W::Wainscot, F::Planks, [2, 0]),
        RoomKind::LaundryRoom => l([235, 190, 215], W::Plain, F::Tiles, [3, 5]),
        RoomKind::Library => l([185, 200, 150], W::Wainscot, F::Planks, [2, 6]),
        RoomKind::Gym => l([170, 230, 175], W::Stripes, F::Carpet, [7, 4]),
    }
}

/// Why a house could not be generated (only for absurd configurations; seeds always succeed).
#[derive(Debug, thiserror::Error)]
#[error("house generation failed for seed {seed}: {reason}")]
pub struct HouseError {
    pub seed: u64,
    pub reason: String,
}

impl House {
    /// Generates the house for `seed`: 4 to 10 rooms. Deterministic.
    pub fn generate(seed: u64) -> Result<House, HouseError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5151);
        let n_rooms = rng.random_range(4..=10usize);
        for attempt in 0..64 {
            if let Some(house) = try_generate(seed, n_rooms, attempt, &mut rng) {
                return Ok(house);
            }
        }
        Err(HouseError {
            seed,
            reason: format!("no connected layout with {n_rooms} rooms in 64 attempts"),
        })
    }

    /// The room whose floor (or walls) contains the point, if any.
    pub fn room_at(&self, x: f32, y: f32) -> Option<usize> {
        let (cx, cy) = ((x / CELL).floor(), (y / CELL).floor());
        self.rooms.iter().position(|r| {
            cx > r.x0 as f32 && cx < r.x1 as f32 && cy > r.y0 as f32 && cy < r.y1 as f32
        })
    }

    /// Width and depth in metres.
    pub fn size_m(&self) -> (f32, f32) {
        (
            (self.width + 1) as f32 * CELL,
            (self.height + 1) as f32 * CELL,
        )
    }
}

fn try_generate(seed: u64, n_rooms: usize, attempt: u32, rng: &mut ChaCha8Rng) -> Option<House> {
    let area = n_rooms as f32 * rng.random_range(15.0..22.0) * (1.0 + 0.05 * attempt as f32);
    let aspect: f32 = rng.random_range(1.0..1.6);
    let w = ((area * aspect).sqrt() / CELL) as u32;
    let h = ((area / aspect).sqrt() / CELL) as u32;
    let (w, h) = if rng.random_bool(0.5) { (w, h) } else { (h, w) };
    let rects = partition(w, h, n_rooms, rng)?;

    // Adjacent pairs: rooms that share enough wall for a doorway with a margin on both sides.
    let mut pairs = Vec::new();
    for a in 0..rects.len() {
        for b in (a + 1)..rects.len() {
            if let Some(span) = shared_wall(&rects[a], &rects[b]) {
                pairs.push((a, b, span));
            }
        }
    }
    pairs.shuffle(rng);
    let mut parent: Vec<usize> = (0..rects.len()).collect();
    fn find(p: &mut [usize], i: usize) -> usize {
        let mut i = i;
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let mut doors = Vec::new();
    for &(a, b, (axis, line, lo, hi)) in &pairs {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        // A spanning tree, plus a few loops so that houses are not all trees.
        if ra != rb || rng.random_bool(0.2) {
            parent[ra] = rb;
            let from = rng.random_range(lo + 3..=hi - 3 - DOOR_CELLS);
            doors.push(Door {
                rooms: [a, b],
                axis,
                line,
                from,
                to: from + DOOR_CELLS,
            });
        }
    }
    let root = find(&mut parent, 0);
    if (0..rects.len()).any(|i| find(&mut parent, i) != root) {
        return None;
    }

    let kinds = assign_kinds(&rects, rng);
    let mut wall_colours = WALL_PALETTE.to_vec();
    wall_colours.shuffle(rng);
    let rooms: Vec<Room> = rects
        .iter()
        .zip(&kinds)
        .enumerate()
        .map(|(i, (r, &kind))| {
            // The draws of the first sim, which picked these at random, are kept (and feed
            // the jitter) so that every house, episode and path is the same as before; only
            // the rooms' looks follow their kind now.
            if !matches!(
                kind,
                RoomKind::Kitchen
                    | RoomKind::Bathroom
                    | RoomKind::LaundryRoom
                    | RoomKind::Bedroom
                    | RoomKind::Gym
                    | RoomKind::Hallway
                    | RoomKind::Library
            ) {
                let _ = [0u8; 3].choose(rng);
            }
            let _ = [0u8; 3].choose(rng);
            let floor_draw = rng.random_range(0..FLOOR_PALETTE.len());
            let lk = look(kind);
            let jitter = wall_colours[i % wall_colours.len()];
            let mut wall_rgb = lk.wall;
            for c in 0..3 {
                let d = (jitter[c] as i32 - 200) / 8; // -4..=5
                wall_rgb[c] = (wall_rgb[c] as i32 + d).clamp(0, 255) as u8;
            }
            Room {
                kind,
                x0: r.x0,
                y0: r.y0,
                x1: r.x1,
                y1: r.y1,
                wall_rgb,
                floor_rgb: FLOOR_PALETTE[lk.floors[floor_draw % 2]],
                floor_pattern: lk.floor_pattern,
                wall_pattern: lk.wall_pattern,
            }
        })
        .collect();
    let ceiling = 225 + rng.random_range(0..25u8);
    let mut house = House {
        id: format!("house_{seed:05}"),
        seed,
        width: w,
        height: h,
        ceiling_rgb: [ceiling, ceiling, ceiling.saturating_sub(8)],
        rooms,
        doors,
        objects: Vec::new(),
    };
    furnish(&mut house, rng);
    Some(house)
}

/// Slicing floor plan: repeatedly split the largest splittable rectangle.
fn partition(w: u32, h: u32, n: usize, rng: &mut ChaCha8Rng) -> Option<Vec<Rect>> {
    let mut rects = vec![Rect {
        x0: 0,
        y0: 0,
        x1: w,
        y1: h,
    }];
    while rects.len() < n {
        let splittable = |r: &Rect| r.x1 - r.x0 >= 2 * MIN_ROOM || r.y1 - r.y0 >= 2 * MIN_ROOM;
        let (idx, _) = rects
            .iter()
            .enumerate()
            .filter(|(_, r)| splittable(r))
            .max_by_key(|(i, r)| ((r.x1 - r.x0) * (r.y1 - r.y0), usize::MAX - i))?;
        let r = rects.swap_remove(idx);
        let (rw, rh) = (r.x1 - r.x0, r.y1 - r.y0);
        let vertical = if rw >= 2 * MIN_ROOM && rh >= 2 * MIN_ROOM {
            rw as f32 * rng.random_range(0.8..1.25) >= rh as f32
        } else {
            rw >= 2 * MIN_ROOM
        };
        if vertical {
            let s = rng.random_range(r.x0 + MIN_ROOM..=r.x1 - MIN_ROOM);
            rects.push(Rect { x1: s, ..r });
            rects.push(Rect { x0: s, ..r });
        } else {
            let s = rng.random_range(r.y0 + MIN_ROOM..=r.y1 - MIN_ROOM);
            rects.push(Rect { y1: s, ..r });
            rects.push(Rect { y0: s, ..r });
        }
    }
    // Stable, position-based order so that room indices do not depend on the split order.
    rects.sort_by_key(|r| (r.y0, r.x0));
    Some(rects)
}

/// The wall two rectangles share, as (axis, line, lo, hi) with the open span lo+1..hi in cells,
/// if it is long enough for a doorway.
fn shared_wall(a: &Rect, b: &Rect) -> Option<(WallAxis, u32, u32, u32)> {
    let need = DOOR_CELLS + 6;
    let overlap = |a0: u32, a1: u32, b0: u32, b1: u32| (a0.max(b0), a1.min(b1));
    if a.x1 == b.x0 || b.x1 == a.x0 {
        let line = if a.x1 == b.x0 { a.x1 } else { a.x0 };
        let (lo, hi) = overlap(a.y0, a.y1, b.y0, b.y1);
        if hi > lo && hi - lo >= need {
            return Some((WallAxis::Vertical, line, lo, hi));
        }
    }
    if a.y1 == b.y0 || b.y1 == a.y0 {
        let line = if a.y1 == b.y0 { a.y1 } else { a.y0 };
        let (lo, hi) = overlap(a.x0, a.x1, b.x0, b.x1);
        if hi > lo && hi - lo >= need {
            return Some((WallAxis::Horizontal, line, lo, hi));
        }
    }
    None
}

fn assign_kinds(rects: &[Rect], rng: &mut ChaCha8Rng) -> Vec<RoomKind> {
    let n = rects.len();
    let mut kinds: Vec<Option<RoomKind>> = vec![None; n];
    // The most elongated room becomes the hallway in larger houses.
    let elong = |r: &Rect| {
        let (w, h) = ((r.x1 - r.x0) as f32, (r.y1 - r.y0) as f32);
        w.max(h) / w.min(h)
    };
    let (hall, e) = rects
        .iter()
        .enumerate()
        .map(|(i, r)| (i, elong(r)))
        .fold((0, 0.0), |acc, x| if x.1 > acc.1 { x } else { acc });
    let mut pool: Vec<RoomKind> = vec![
        RoomKind::Bedroom,
        RoomKind::Kitchen,
        RoomKind::LivingRoom,
        RoomKind::Bathroom,
    ];
    let mut extra = vec![
        RoomKind::Office,
        RoomKind::DiningRoom,
        RoomKind::LaundryRoom,
        RoomKind::Library,
        RoomKind::Gym,
    ];
    extra.shuffle(rng);
    if n >= 6 || e >= 1.8 {
        kinds[hall] = Some(RoomKind::Hallway);
    } else {
        extra.push(RoomKind::Hallway);
    }
    pool.extend(extra);
    let mut order: Vec<usize> = (0..n).filter(|&i| kinds[i].is_none()).collect();
    order.shuffle(rng);
    for (slot, i) in order.into_iter().enumerate() {
        kinds[i] = Some(pool[slot]);
    }
    kinds
        .into_iter()
        .map(|k| k.unwrap_or(RoomKind::Office))
        .collect()
}

/// Places 1 to 4 landmarks per room, each (category, colour) unique in the house, clear of
/// doorways and of each other, never cutting a room off.
fn furnish(house: &mut House, rng: &mut ChaCha8Rng) {
    let mut used: Vec<(Category, Colour)> = Vec::new();
    for room_idx in 0..house.rooms.len() {
        let room = house.rooms[room_idx].clone();
        let mut cats = room.kind.furniture().to_vec();
        cats.shuffle(rng);
        let want = if room.kind == RoomKind::Hallway {
            rng.random_range(1..=2)
        } else {
            rng.random_range(2..=4)
        };
        let mut placed = 0;
        for cat in cats {
            if placed == want {
                break;
            }
            let mut colours = Colour::ALL.to_vec();
            colours.shuffle(rng);
            let Some(colour) = colours.into_iter().find(|c| !used.contains(&(cat, *c))) else {
                continue;
            };
            for _ in 0..40 {
                let Some(obj) = propose(house, room_idx, &room, cat, colour, rng) else {
                    continue;
                };
                house.objects.push(obj);
                if crate::world::World::all_rooms_connected(house) {
                    used.push((cat, colour));
                    placed += 1;
                    break;
                }
                house.objects.pop();
            }
        }
    }
}

fn propose(
    house: &House,
    room_idx: usize,
    room: &Room,
    cat: Category,
    colour: Colour,
    rng: &mut ChaCha8Rng,
) -> Option<Object> {
    let (fx0, fy0, fx1, fy1) = room.floor_rect();
    let (w, d, against_wall) = cat.footprint();
    let gap = 0.05;
    let (x0, y0, x1, y1, facing) = if against_wall {
        let side = rng.random_range(0..4u8);
        match side {
            // Against the west wall, facing +x.
            0 | 2 => {
                let span = fy1 - fy0 - w - 2.0 * gap;
                if span <= 0.0 {
                    return None;
                }
                let y = fy0 + gap + rng.random_range(0.0..span);
                if side == 0 {
                    (fx0 + gap, y, fx0 + gap + d, y + w, 0)
                } else {
                    (fx1 - gap - d, y, fx1 - gap, y + w, 2)
                }
            }
            _ => {
                let span = fx1 - fx0 - w - 2.0 * gap;
                if span <= 0.0 {
                    return None;
                }
                let x = fx0 + gap + rng.random_range(0.0..span);
                if side == 1 {
                    (x, fy0 + gap, x + w, fy0 + gap + d, 1)
                } else {
                    (x, fy1 - gap - d, x + w, fy1 - gap, 3)
                }
            }
        }
    } else {
        let m = 0.6;
        let (sx, sy) = (fx1 - fx0 - w - 2.0 * m, fy1 - fy0 - d - 2.0 * m);
        if sx <= 0.0 || sy <= 0.0 {
            return None;
        }
        let x = fx0 + m + rng.random_range(0.0..sx);
        let y = fy0 + m + rng.random_range(0.0..sy);
        (x, y, x + w, y + d, rng.random_range(0..4u8))
    };
    let obj = Object {
        category: cat,
        colour,
        room: room_idx,
        x0,
        y0,
        x1,
        y1,
        facing,
    };
    // Keep doorways clear and leave walking room between objects.
    if house.doors.iter().any(|door| {
        door.rooms.contains(&room_idx) && {
            let (cx, cy) = door.centre();
            obj.distance_to(cx, cy) < 1.3
        }
    }) {
        return None;
    }
    let clear = house.objects.iter().all(|o| {
        o.room != room_idx || {
            let dx = (o.x0 - obj.x1).max(obj.x0 - o.x1);
            let dy = (o.y0 - obj.y1).max(obj.y0 - o.y1);
            dx.max(dy) > 0.6
        }
    });
    clear.then_some(obj)
}
