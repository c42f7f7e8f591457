mod common;

use pthink_sim::house::{Category, Colour};
use pthink_sim::{Camera, House, Label, Pose, Renderer, World};

/// The open test room with one wardrobe (2 m tall) against the +x wall, ahead of a camera at
/// (2, 2) facing +x.
fn room_with_wardrobe() -> World {
    let base = common::open_room(4.0, 4.0);
    let mut house: House = base.house.clone();
    let wardrobe = (3.4, 1.6, 4.0, 2.4);
    house
        .objects
        .push(common::landmark(Category::Wardrobe, Colour::Red, wardrobe));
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

#[test]
fn each_landmark_pixel_names_its_landmark_and_a_hidden_one_covers_none() {
    let mut world = room_with_wardrobe();
    let mut house = world.house.clone();
    // A second wardrobe, behind the first along the view axis (hidden), and a third to the right.
    for at in [(3.8, 1.8, 4.0, 2.2), (3.4, 0.2, 4.0, 1.0)] {
        let o = common::landmark(Category::Wardrobe, Colour::Blue, at);
        house.objects.push(o);
    }
    world = World::new(house);
    let r = Renderer::new(&world, Camera::square(64));
    let d = r.render_dense(&world, &Pose::new(2.0, 2.0, 0.0));
    // Labels and landmark indices agree pixel by pixel.
    for (l, &o) in d.labels.iter().zip(&d.objects) {
        match l {
            Label::Object(c) => {
                assert!(o >= 1, "a landmark pixel without its landmark");
                assert_eq!(world.house.objects[o as usize - 1].category, *c);
            }
            _ => assert_eq!(o, 0, "{l:?} is no landmark"),
        }
    }
    let n = world.house.objects.len();
    // Pixels per landmark, by its index in `House::objects`.
    let px: Vec<usize> = (1..=n as u16)
        .map(|k| d.objects.iter().filter(|&&o| o == k).count())
        .collect();
    assert_eq!(px.len(), n);
    assert!(
        px[n - 3] > 300,
        "the wardrobe ahead fills the centre: {px:?}"
    );
    assert_eq!(px[n - 2], 0, "the one behind it is hidden: {px:?}");
    assert!(px[n - 1] > 0, "the one to the right shows: {px:?}");
    // The centre pixel shows the nearest wardrobe.
    assert_eq!(d.objects[32 * 64 + 32] as usize, n - 2);
}
