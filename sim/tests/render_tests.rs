mod common;

use pthink_sim::house::{Category, Colour, Object};
use pthink_sim::{Camera, House, Label, Pose, Renderer, World};

/// The open test room with one wardrobe (2 m tall) against the +x wall, ahead of a camera at
/// (2, 2) facing +x.
fn room_with_wardrobe() -> World {
    let base = common::open_room(4.0, 4.0);
    let mut house: House = base.house.clone();
    house.objects.push(Object {
        category: Category::Wardrobe,
        colour: Colour::Red,
        room: 0,
        x0: 3.4,
        y0: 1.6,
        x1: 4.0,
        y1: 2.4,
        facing: 2,
    });
    World::new(house)
}

#[test]
fn dense_rendering_gives_the_same_frame_and_labels_what_each_pixel_shows() {
    let world = room_with_wardrobe();
    let r = Renderer::new(&world, Camera::square(64));
    let pose = Pose::new(2.0, 2.0, 0.0);
    let d = r.render_dense(&world, &pose);
    assert_eq!(d.frame, r.render(&world, &pose), "labels change no pixel");
    assert_eq!(d.depth, r.render_depth(&world, &pose).1);
    let at = |x: usize, y: usize| d.labels[y * 64 + x];
    // The wardrobe fills the centre; the floor is at the bottom, the ceiling at the top, and
    // the room's own wall at the left and right edges.
    assert_eq!(at(32, 32), Label::Object(Category::Wardrobe));
    assert_eq!(at(32, 63), Label::Floor);
    assert_eq!(at(32, 0), Label::Ceiling);
    assert_eq!(at(1, 30), Label::Wall(Some(0)));
    assert_eq!(at(62, 30), Label::Wall(Some(0)));
    // Object pixels are exactly those nearer than the wall behind them along their column.
    let wall = d.depth[30 * 64 + 1];
    assert!(d.depth[32 * 64 + 32] < wall);
}

#[test]
fn without_the_object_its_pixels_show_the_wall() {
    let world = common::open_room(4.0, 4.0);
    let r = Renderer::new(&world, Camera::square(64));
    let d = r.render_dense(&world, &Pose::new(2.0, 2.0, 0.0));
    assert!(d
        .labels
        .iter()
        .all(|l| matches!(l, Label::Floor | Label::Ceiling | Label::Wall(Some(0)))));
    assert_eq!(d.labels[32 * 64 + 32], Label::Wall(Some(0)));
}
