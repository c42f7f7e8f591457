mod common;

use pthink_sim::action::{heading_to_quaternion, quaternion_to_heading};
use pthink_sim::house::AGENT_RADIUS;
use pthink_sim::{Action, Pose};
use std::f32::consts::PI;

#[test]
fn exactly_ten_actions_with_unique_names() {
    assert_eq!(Action::ALL.len(), 10);
    for (i, a) in Action::ALL.iter().enumerate() {
        assert_eq!(a.index(), i);
        assert_eq!(Action::from_name(a.name()), Some(*a));
        let json = serde_json::to_string(a).unwrap();
        assert_eq!(json, format!("\"{}\"", a.name()));
    }
    assert!("jump".parse::<Action>().is_err());
}

#[test]
fn forward_moves_the_stated_distance_in_open_space() {
    let world = common::open_room(10.0, 10.0);
    for (a, d) in [
        (Action::Forward25, 0.25),
        (Action::Forward50, 0.5),
        (Action::Forward75, 0.75),
    ] {
        for deg in [0.0f32, 30.0, 90.0, 135.0, -60.0] {
            let p = Pose::new(5.0, 5.0, deg.to_radians());
            let q = world.apply(p, a);
            assert!(
                (q.dist(&p) - d).abs() < 1e-4,
                "{a} at {deg}: moved {}",
                q.dist(&p)
            );
            assert!((q.heading - p.heading).abs() < 1e-6);
            let (dx, dy) = p.dir();
            assert!((q.x - p.x - dx * d).abs() < 1e-4 && (q.y - p.y - dy * d).abs() < 1e-4);
        }
    }
}

#[test]
fn turns_rotate_in_place_by_their_angle() {
    let world = common::open_room(4.0, 4.0);
    let p = Pose::new(2.0, 2.0, 0.0);
    for a in Action::ALL.iter().filter(|a| a.is_turn()) {
        let q = world.apply(p, *a);
        assert_eq!((q.x, q.y), (p.x, p.y));
        assert!((q.heading - a.turn_deg().to_radians()).abs() < 1e-6, "{a}");
    }
    // 24 left turns of 15 degrees come back to the start heading.
    let mut q = p;
    for _ in 0..24 {
        q = world.apply(q, Action::Left15);
    }
    assert!(q.heading.abs() < 1e-4);
    assert_eq!(world.apply(p, Action::Stop), p);
}

#[test]
fn a_move_stops_at_contact_with_a_wall() {
    // Floor spans x in [0.1, 4.1]; the east wall's inner face is at x = 4.1.
    let world = common::open_room(4.0, 4.0);
    let mut p = Pose::new(3.0, 2.0, 0.0);
    for _ in 0..5 {
        p = world.apply(p, Action::Forward75);
    }
    let gap = 4.1 - p.x;
    assert!(
        gap >= AGENT_RADIUS - 0.05,
        "agent inside the wall margin: gap {gap}"
    );
    assert!(gap <= AGENT_RADIUS + 0.12, "stopped too early: gap {gap}");
    assert!(world.is_navigable(p.x, p.y));
    // Further moves into the wall change nothing.
    assert_eq!(world.apply(p, Action::Forward25), p);
    // A move at a slant stops at contact too, never passing through.
    let q = world.apply(Pose::new(3.5, 2.0, 0.3), Action::Forward75);
    assert!(q.x < 4.1 - AGENT_RADIUS + 0.05);
}

#[test]
fn moves_never_cross_walls_in_generated_houses() {
    let house = pthink_sim::House::generate(7).unwrap();
    let world = pthink_sim::World::new(house);
    let (w, h) = world.grid_size();
    let mut n = 0;
    for i in (0..w * h).step_by(37) {
        let (x, y) = (((i % w) as f32 + 0.5) * 0.1, ((i / w) as f32 + 0.5) * 0.1);
        if !world.is_navigable(x, y) {
            continue;
        }
        for k in 0..8 {
            let p = Pose::new(x, y, k as f32 * PI / 4.0);
            let q = world.apply(p, Action::Forward75);
            assert!(
                world.segment_clear((p.x, p.y), (q.x, q.y)),
                "move from {p:?} to {q:?} crosses an obstacle"
            );
            n += 1;
        }
    }
    assert!(n > 100);
}

#[test]
fn quaternion_round_trip() {
    for k in -12..=12 {
        let h = k as f32 * PI / 12.0;
        let q = heading_to_quaternion(h);
        let back = quaternion_to_heading(q).unwrap();
        let diff = pthink_sim::action::wrap_angle(back - h);
        assert!(diff.abs() < 1e-5, "{h} -> {q:?} -> {back}");
    }
    assert!(quaternion_to_heading([0.0, 0.5, 0.0, 0.5]).is_none());
    assert!(quaternion_to_heading([
        std::f32::consts::FRAC_1_SQRT_2,
        0.0,
        0.0,
        std::f32::consts::FRAC_1_SQRT_2
    ])
    .is_none());
}

/// Rooms look like their kind (as kitchens and bathrooms do in real homes): one wall texture
/// and floor texture per kind, and a wall colour nearer its own kind's than any other kind's,
/// learned on train houses and checked on unseen ones. The first sim drew wall colours at
/// random per room, and a room's kind could not be told from its walls.
#[test]
fn a_room_looks_like_its_kind() {
    use pthink_sim::house::{House, RoomKind};
    use std::collections::HashMap;
    let mut sums: HashMap<RoomKind, ([f64; 3], f64)> = HashMap::new();
    let mut textures = HashMap::new();
    for seed in 0..60 {
        for r in House::generate(seed).unwrap().rooms {
            let e = sums.entry(r.kind).or_insert(([0.0; 3], 0.0));
            for c in 0..3 {
                e.0[c] += r.wall_rgb[c] as f64;
            }
            e.1 += 1.0;
            let t = textures
                .entry(r.kind)
                .or_insert((r.wall_pattern, r.floor_pattern));
            assert_eq!(*t, (r.wall_pattern, r.floor_pattern), "{:?}", r.kind);
        }
    }
    assert_eq!(sums.len(), RoomKind::ALL.len(), "every kind appears");
    let means: Vec<(RoomKind, [f64; 3])> = sums
        .iter()
        .map(|(k, (s, n))| (*k, [s[0] / n, s[1] / n, s[2] / n]))
        .collect();
    let (mut rooms, mut right) = (0, 0);
    for seed in 500_000..500_030 {
        for r in House::generate(seed).unwrap().rooms {
            let d = |m: &[f64; 3]| -> f64 {
                (0..3).map(|c| (m[c] - r.wall_rgb[c] as f64).powi(2)).sum()
            };
            let nearest = means
                .iter()
                .min_by(|a, b| d(&a.1).total_cmp(&d(&b.1)))
                .unwrap()
                .0;
            rooms += 1;
            right += (nearest == r.kind) as usize;
            assert_eq!(
                textures[&r.kind],
                (r.wall_pattern, r.floor_pattern),
                "{:?}",
                r.kind
            );
        }
    }
    assert!(rooms > 100, "{rooms}");
    assert_eq!(right, rooms, "rooms whose wall colour names their kind");
}
