#![allow(dead_code)]
use pthink_sim::house::{FloorPattern, Room, RoomKind, WallPattern};
use pthink_sim::{House, World};

/// A single empty room, `w` x `h` metres of floor, walls at the cell lines 0 and w*10+1.
pub fn open_room(w: f32, h: f32) -> World {
    let (cw, ch) = ((w * 10.0).round() as u32 + 1, (h * 10.0).round() as u32 + 1);
    World::new(House {
        id: "test_room".into(),
        seed: 0,
        width: cw,
        height: ch,
        ceiling_rgb: [240, 240, 240],
        rooms: vec![Room {
            kind: RoomKind::Office,
            x0: 0,
            y0: 0,
            x1: cw,
            y1: ch,
            wall_rgb: [200, 180, 160],
            floor_rgb: [120, 90, 60],
            floor_pattern: FloorPattern::Planks,
            wall_pattern: WallPattern::Plain,
        }],
        doors: vec![],
        objects: vec![],
    })
}

/// A landmark of `category` in room 0 over `x0, y0, x1, y1` (metres), `facing` 2 (as the
/// wardrobe against the +x wall of the render tests).
pub fn landmark(
    category: pthink_sim::house::Category,
    colour: pthink_sim::house::Colour,
    (x0, y0, x1, y1): (f32, f32, f32, f32),
) -> pthink_sim::house::Object {
    pthink_sim::house::Object {
        category,
        colour,
        room: 0,
        x0,
        y0,
        x1,
        y1,
        facing: 2,
    }
}
