//! Egocentric RGB renderer: a column ray caster with a per-column depth buffer. Walls (with
//! height, door frames and lintels) are traced through the cell grid by DDA; landmark objects
//! are extruded boxes and cylinders intersected analytically, with visible tops and bottoms;
//! floor and ceiling are textured per pixel. Deterministic: the same pose gives the same bytes.

use crate::action::Pose;
use crate::house::{
    Category, FloorPattern, Object, WallPattern, CAMERA_HEIGHT, CEILING_HEIGHT, CELL,
};
use crate::world::{Material, World};
use serde::{Deserialize, Serialize};

/// An RGB image, row-major `height x width x 3` bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Frame {
    pub fn black(width: u32, height: u32) -> Frame {
        Frame {
            width,
            height,
            data: vec![0; (width * height * 3) as usize],
        }
    }

    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * self.width + x) * 3) as usize;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// PNG bytes of the frame.
    pub fn to_png(&self) -> Result<Vec<u8>, crate::SimError> {
        crate::map::encode_png(self.width, self.height, &self.data)
    }
}

/// Camera settings. HFOV 90 degrees with square pixels, as R2R-CE's camera.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub hfov_deg: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            width: 64,
            height: 64,
            hfov_deg: 90.0,
        }
    }
}

impl Camera {
    pub fn square(size: u32) -> Camera {
        Camera {
            width: size,
            height: size,
            ..Camera::default()
        }
    }
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    Box { x0: f32, y0: f32, x1: f32, y1: f32 },
    Cylinder { cx: f32, cy: f32, r: f32 },
}

/// What one pixel shows: the renderer's semantic label (the base model's dense target).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Label {
    Ceiling,
    Floor,
    /// A wall, with the room (index into `House::rooms`) whose side of it the camera sees;
    /// `None` for the outer boundary seen from outside every room.
    Wall(Option<usize>),
    /// A doorway's wooden frame or lintel.
    Door,
    /// A landmark.
    Object(Category),
}

/// A frame with its depth map and its per-pixel labels (row-major, `height x width`).
#[derive(Clone, Debug)]
pub struct Dense {
    pub frame: Frame,
    /// Distance along the view axis of what each pixel shows, metres.
    pub depth: Vec<f32>,
    pub labels: Vec<Label>,
    /// Which landmark each pixel shows: its index in `House::objects` plus one; 0 where the
    /// pixel shows no landmark (two landmarks of one category stay apart, as `labels` cannot
    /// keep them).
    pub objects: Vec<u16>,
}

#[derive(Clone, Copy, Debug)]
struct Part {
    shape: Shape,
    z0: f32,
    z1: f32,
    rgb: [f32; 3],
    label: Label,
    /// The landmark's index in `House::objects` plus one.
    object: u16,
    /// Bounding circle for culling.
    bx: f32,
    by: f32,
    br: f32,
}

const FRAME_RGB: [f32; 3] = [92.0, 58.0, 34.0];
const DARK_RGB: [f32; 3] = [45.0, 40.0, 38.0];
const WHITE_RGB: [f32; 3] = [235.0, 235.0, 230.0];
const POT_RGB: [f32; 3] = [170.0, 90.0, 55.0];
const LINTEL_Z: f32 = 2.1;
const NEAR: f32 = 0.02;

/// Renders egocentric frames of one world at one camera setting.
#[derive(Clone, Debug)]
pub struct Renderer {
    camera: Camera,
    parts: Vec<Part>,
    /// Ray direction offsets per column (tan of the column angle).
    xcam: Vec<f32>,
    focal: f32,
}

impl Renderer {
    pub fn new(world: &World, camera: Camera) -> Renderer {
        let parts = world
            .house
            .objects
            .iter()
            .enumerate()
            .flat_map(|(i, o)| {
                object_parts(o).into_iter().map(move |p| Part {
                    object: u16::try_from(i + 1).unwrap_or(u16::MAX),
                    ..p
                })
            })
            .collect();
        let focal = camera.width as f32 * 0.5 / (camera.hfov_deg.to_radians() * 0.5).tan();
        let xcam = (0..camera.width)
            .map(|c| (c as f32 + 0.5 - camera.width as f32 * 0.5) / focal)
            .collect();
        Renderer {
            camera,
            parts,
            xcam,
            focal,
        }
    }

    pub fn camera(&self) -> Camera {
        self.camera
    }

    pub fn render(&self, world: &World, pose: &Pose) -> Frame {
        let mut frame = Frame::black(self.camera.width, self.camera.height);
        self.render_into(world, pose, &mut frame.data);
        frame
    }

    /// Renders into `out` (`height * width * 3` bytes).
    pub fn render_into(&self, world: &World, pose: &Pose, out: &mut [u8]) {
        self.render_full(world, pose, out, None);
    }

    /// The frame and its depth map: the distance along the view axis of what each pixel shows,
    /// metres, row-major `height x width` (what a depth camera gives; the base model's dense
    /// target).
    pub fn render_depth(&self, world: &World, pose: &Pose) -> (Frame, Vec<f32>) {
        let d = self.render_dense(world, pose);
        (d.frame, d.depth)
    }

    /// The frame, its depth map and what each pixel shows (the scene state behind it: the
    /// base model's dense targets; a real robot has no such labels).
    pub fn render_dense(&self, world: &World, pose: &Pose) -> Dense {
        let n = (self.camera.width * self.camera.height) as usize;
        let mut frame = Frame::black(self.camera.width, self.camera.height);
        let mut depth = vec![0f32; n];
        let mut labels = vec![Label::Ceiling; n];
        let mut objects = vec![0u16; n];
        self.render_full(
            world,
            pose,
            &mut frame.data,
            Some((&mut depth, &mut labels, &mut objects)),
        );
        Dense {
            frame,
            depth,
            labels,
            objects,
        }
    }

    fn render_full(
        &self,
        world: &World,
        pose: &Pose,
        out: &mut [u8],
        mut dense: Option<(&mut [f32], &mut [Label], &mut [u16])>,
    ) {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        debug_assert_eq!(out.len(), w * h * 3);
        let (fx, fy) = pose.dir();
        let (rx, ry) = (fy, -fx);
        let half = h as f32 * 0.5;
        let f = self.focal;
        let mut zbuf = vec![f32::INFINITY; h];
        let mut col = vec![[0f32; 3]; h];
        let mut lab = vec![(Label::Ceiling, 0u16); h];
        // Parts in front of the camera only.
        let visible: Vec<&Part> = self
            .parts
            .iter()
            .filter(|p| (p.bx - pose.x) * fx + (p.by - pose.y) * fy > -p.br)
            .collect();
        for c in 0..w {
            let xc = self.xcam[c];
            let (dx, dy) = (fx + xc * rx, fy + xc * ry);
            zbuf.iter_mut().for_each(|z| *z = f32::INFINITY);
            let hit = cast(world, pose.x, pose.y, dx, dy);
            let t = hit.t.max(NEAR);
            // Wall slice.
            let top = half - f * (CEILING_HEIGHT - CAMERA_HEIGHT) / t;
            let bottom = half + f * CAMERA_HEIGHT / t;
            let (r0, r1) = (
                top.max(0.0).ceil() as usize,
                (bottom.min(h as f32).ceil() as usize).min(h),
            );
            let shade = shade_dist(t) * if hit.side == 0 { 0.86 } else { 1.0 };
            let wall = match hit.material {
                Material::Frame => Label::Door,
                _ => Label::Wall(room_of(hit.from)),
            };
            for r in r0.min(h)..r1 {
                let z = CAMERA_HEIGHT - (r as f32 + 0.5 - half) * t / f;
                col[r] = scale(wall_texel(world, &hit, z), shade);
                zbuf[r] = t;
                lab[r] = (wall, 0);
            }
            // Floor and ceiling outside the wall slice.
            for r in 0..h {
                if zbuf[r].is_finite() {
                    continue;
                }
                let v = r as f32 + 0.5 - half;
                if v > 0.0 {
                    let tf = f * CAMERA_HEIGHT / v;
                    col[r] = scale(
                        floor_texel(world, pose.x + tf * dx, pose.y + tf * dy),
                        shade_dist(tf),
                    );
                    zbuf[r] = tf;
                    lab[r] = (Label::Floor, 0);
                } else {
                    let tc = f * (CEILING_HEIGHT - CAMERA_HEIGHT) / -v;
                    col[r] = scale(
                        ceiling_texel(world, pose.x + tc * dx, pose.y + tc * dy),
                        shade_dist(tc),
                    );
                    zbuf[r] = tc;
                    lab[r] = (Label::Ceiling, 0);
                }
            }
            // Door lintels between the camera and the wall.
            for &lt in hit.lintels.iter().flatten() {
                if lt >= t {
                    continue;
                }
                let a = half - f * (CEILING_HEIGHT - CAMERA_HEIGHT) / lt;
                let b = half - f * (LINTEL_Z - CAMERA_HEIGHT) / lt;
                paint(
                    (&mut col, &mut zbuf, &mut lab),
                    (a, b),
                    lt,
                    scale(FRAME_RGB, shade_dist(lt)),
                    (Label::Door, 0),
                );
            }
            // Objects.
            for p in &visible {
                let Some((tin, tout, lit)) = intersect(&p.shape, pose.x, pose.y, dx, dy) else {
                    continue;
                };
                if tout < NEAR || tin >= t {
                    continue;
                }
                let tin = tin.max(NEAR);
                let side = scale(p.rgb, shade_dist(tin) * lit);
                let a = half - f * (p.z1 - CAMERA_HEIGHT) / tin;
                let b = half - f * (p.z0 - CAMERA_HEIGHT) / tin;
                let label = (p.label, p.object);
                paint((&mut col, &mut zbuf, &mut lab), (a, b), tin, side, label);
                if CAMERA_HEIGHT > p.z1 {
                    // Top face: rows between the far and near edges, depth from the plane.
                    let a = half + f * (CAMERA_HEIGHT - p.z1) / tout.min(t);
                    let b = half + f * (CAMERA_HEIGHT - p.z1) / tin;
                    let top = scale(p.rgb, 1.08);
                    paint_plane(
                        (&mut col, &mut zbuf, &mut lab),
                        (a, b),
                        (half, f),
                        CAMERA_HEIGHT - p.z1,
                        top,
                        label,
                    );
                } else if CAMERA_HEIGHT < p.z0 {
                    let a = half - f * (p.z0 - CAMERA_HEIGHT) / tin;
                    let b = half - f * (p.z0 - CAMERA_HEIGHT) / tout.min(t);
                    let under = scale(p.rgb, 0.6);
                    paint_plane(
                        (&mut col, &mut zbuf, &mut lab),
                        (a, b),
                        (half, f),
                        p.z0 - CAMERA_HEIGHT,
                        under,
                        label,
                    );
                }
            }
            for (r, rgb) in col.iter().enumerate() {
                let o = (r * w + c) * 3;
                for k in 0..3 {
                    out[o + k] = rgb[k].clamp(0.0, 255.0) as u8;
                }
            }
            if let Some((d, l, o)) = dense.as_mut() {
                for r in 0..h {
                    d[r * w + c] = zbuf[r];
                    (l[r * w + c], o[r * w + c]) = lab[r];
                }
            }
        }
    }
}

/// One column's colour, depth and label buffers (each label with its landmark, as in
/// [`Dense::objects`]).
type Column<'a> = (&'a mut [[f32; 3]], &'a mut [f32], &'a mut [(Label, u16)]);

/// Paints rows `a..b` at one depth where nothing nearer is.
fn paint(
    (col, zbuf, lab): Column,
    (a, b): (f32, f32),
    depth: f32,
    rgb: [f32; 3],
    label: (Label, u16),
) {
    let h = col.len();
    let r0 = a.max(0.0).ceil() as usize;
    let r1 = (b.min(h as f32).ceil().max(0.0) as usize).min(h);
    for r in r0.min(h)..r1 {
        if depth < zbuf[r] {
            zbuf[r] = depth;
            col[r] = rgb;
            lab[r] = label;
        }
    }
}

/// Paints rows `a..b` of a horizontal plane `dz` metres from the eye (depth varies per row).
fn paint_plane(
    (col, zbuf, lab): Column,
    (a, b): (f32, f32),
    (half, f): (f32, f32),
    dz: f32,
    rgb: [f32; 3],
    label: (Label, u16),
) {
    let h = col.len();
    let r0 = a.max(0.0).ceil() as usize;
    let r1 = (b.min(h as f32).ceil().max(0.0) as usize).min(h);
    for r in r0.min(h)..r1 {
        let v = (r as f32 + 0.5 - half).abs().max(1e-3);
        let depth = f * dz / v;
        if depth < zbuf[r] {
            zbuf[r] = depth;
            col[r] = scale(rgb, shade_dist(depth));
            lab[r] = label;
        }
    }
}

struct Hit {
    /// Perpendicular depth of the wall hit.
    t: f32,
    /// 0: the ray crossed an x boundary (a wall facing +-x), 1: a y boundary.
    side: u8,
    /// Coordinate along the wall face, metres.
    u: f32,
    material: Material,
    /// The cell the ray came from (the room whose wall it sees).
    from: Material,
    /// Depths at which the ray entered doorway cells (up to two).
    lintels: [Option<f32>; 2],
}

/// Grid DDA in cell units; `t` is in the ray's own parameter, which is perpendicular depth
/// because the direction is forward + xcam * right.
fn cast(world: &World, px: f32, py: f32, dx: f32, dy: f32) -> Hit {
    let (gx, gy) = (px / CELL, py / CELL);
    let (mut cx, mut cy) = (gx.floor() as i32, gy.floor() as i32);
    let ddx = if dx == 0.0 {
        f32::INFINITY
    } else {
        (1.0 / dx).abs()
    };
    let ddy = if dy == 0.0 {
        f32::INFINITY
    } else {
        (1.0 / dy).abs()
    };
    let (sx, mut side_x) = if dx < 0.0 {
        (-1, (gx - cx as f32) * ddx)
    } else {
        (1, (cx as f32 + 1.0 - gx) * ddx)
    };
    let (sy, mut side_y) = if dy < 0.0 {
        (-1, (gy - cy as f32) * ddy)
    } else {
        (1, (cy as f32 + 1.0 - gy) * ddy)
    };
    let (w, h) = world.grid_size();
    let mut from = world.material_at(px, py);
    let mut lintels = [None, None];
    let mut in_door = matches!(from, Material::Door(_));
    for _ in 0..(w + h) * 2 {
        let side;
        let t;
        if side_x < side_y {
            t = side_x;
            side_x += ddx;
            cx += sx;
            side = 0;
        } else {
            t = side_y;
            side_y += ddy;
            cy += sy;
            side = 1;
        }
        if cx < 0 || cy < 0 || cx >= w as i32 || cy >= h as i32 {
            return Hit {
                t: t * CELL,
                side,
                u: 0.0,
                material: Material::Wall,
                from,
                lintels,
            };
        }
        let m = world.cells[cy as usize * w + cx as usize];
        match m {
            Material::Wall | Material::Frame => {
                let tm = t * CELL;
                let u = if side == 0 {
                    py + tm * dy
                } else {
                    px + tm * dx
                };
                return Hit {
                    t: tm,
                    side,
                    u,
                    material: m,
                    from,
                    lintels,
                };
            }
            Material::Door(_) => {
                if !in_door {
                    if let Some(slot) = lintels.iter_mut().find(|s| s.is_none()) {
                        *slot = Some(t * CELL);
                    }
                }
                in_door = true;
            }
            Material::Floor(_) => in_door = false,
        }
        from = m;
    }
    Hit {
        t: 100.0,
        side: 0,
        u: 0.0,
        material: Material::Wall,
        from,
        lintels,
    }
}

/// Ray against a 2D shape: (t_in, t_out, lighting factor of the entry face).
fn intersect(shape: &Shape, px: f32, py: f32, dx: f32, dy: f32) -> Option<(f32, f32, f32)> {
    match *shape {
        Shape::Box { x0, y0, x1, y1 } => {
            let (mut tmin, mut tmax) = (f32::NEG_INFINITY, f32::INFINITY);
            let mut face = 0;
            for (axis, (p, d, lo, hi)) in
                [(px, dx, x0, x1), (py, dy, y0, y1)].into_iter().enumerate()
            {
                if d.abs() < 1e-9 {
                    if p < lo || p > hi {
                        return None;
                    }
                    continue;
                }
                let (a, b) = ((lo - p) / d, (hi - p) / d);
                let (a, b) = if a < b { (a, b) } else { (b, a) };
                if a > tmin {
                    tmin = a;
                    face = axis;
                }
                tmax = tmax.min(b);
            }
            if tmin > tmax || tmax <= 0.0 {
                return None;
            }
            Some((tmin, tmax, if face == 0 { 0.82 } else { 1.0 }))
        }
        Shape::Cylinder { cx, cy, r } => {
            let (ox, oy) = (px - cx, py - cy);
            let a = dx * dx + dy * dy;
            let b = 2.0 * (dx * ox + dy * oy);
            let c = ox * ox + oy * oy - r * r;
            let disc = b * b - 4.0 * a * c;
            if disc < 0.0 {
                return None;
            }
            let s = disc.sqrt();
            let (t0, t1) = ((-b - s) / (2.0 * a), (-b + s) / (2.0 * a));
            if t1 <= 0.0 {
                return None;
            }
            // Lambert-like shading from a fixed light direction.
            let (nx, ny) = ((ox + t0 * dx) / r, (oy + t0 * dy) / r);
            let lit = 0.7 + 0.3 * (nx * 0.6 + ny * 0.8).max(0.0);
            Some((t0, t1, lit))
        }
    }
}

fn shade_dist(t: f32) -> f32 {
    1.0 / (1.0 + 0.045 * t)
}

fn scale(c: [f32; 3], s: f32) -> [f32; 3] {
    [c[0] * s, c[1] * s, c[2] * s]
}

fn rgbf(c: [u8; 3]) -> [f32; 3] {
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

/// Deterministic integer hash for textures.
fn hash2(x: i32, y: i32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343) ^ (y as u32).wrapping_mul(0xd816_3841);
    h ^= h >> 13;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 16;
    (h & 0xffff) as f32 / 65535.0
}

fn room_of(m: Material) -> Option<usize> {
    match m {
        Material::Floor(r) | Material::Door(r) => Some(r as usize),
        _ => None,
    }
}

fn wall_texel(world: &World, hit: &Hit, z: f32) -> [f32; 3] {
    if hit.material == Material::Frame {
        return FRAME_RGB;
    }
    let Some(room) = room_of(hit.from).map(|r| &world.house.rooms[r]) else {
        return [150.0, 150.0, 150.0];
    };
    let base = rgbf(room.wall_rgb);
    if z < 0.1 {
        return scale(base, 0.5);
    }
    match room.wall_pattern {
        WallPattern::Plain => base,
        WallPattern::Stripes => {
            if ((hit.u / 0.25).floor() as i32) & 1 == 0 {
                base
            } else {
                scale(base, 0.88)
            }
        }
        WallPattern::Wainscot => {
            if z < 0.9 {
                scale(base, 0.72)
            } else if z < 0.96 {
                WHITE_RGB
            } else {
                base
            }
        }
    }
}

fn floor_texel(world: &World, x: f32, y: f32) -> [f32; 3] {
    let m = world.material_at(x, y);
    let room = match m {
        Material::Floor(r) => &world.house.rooms[r as usize],
        Material::Door(_) => return FRAME_RGB,
        _ => return [60.0, 60.0, 60.0],
    };
    let base = rgbf(room.floor_rgb);
    match room.floor_pattern {
        FloorPattern::Tiles => {
            let (u, v) = (x / 0.5, y / 0.5);
            if u.fract() < 0.05 || v.fract() < 0.05 {
                scale(base, 0.6)
            } else if ((u.floor() + v.floor()) as i32) & 1 == 0 {
                base
            } else {
                scale(base, 0.82)
            }
        }
        FloorPattern::Planks => {
            let board = (y / 0.2).floor() as i32;
            let tone = 0.85 + 0.2 * hash2(board, 7);
            let joint = ((x + hash2(board, 3) * 1.3) / 1.2).fract();
            if (y / 0.2).fract() < 0.06 || joint < 0.015 {
                scale(base, 0.55)
            } else {
                scale(base, tone)
            }
        }
        FloorPattern::Carpet => {
            let n = hash2((x / 0.05).floor() as i32, (y / 0.05).floor() as i32);
            scale(base, 0.9 + 0.12 * n)
        }
    }
}

fn ceiling_texel(world: &World, x: f32, y: f32) -> [f32; 3] {
    let base = rgbf(world.house.ceiling_rgb);
    if (x / 1.0).fract() < 0.02 || (y / 1.0).fract() < 0.02 {
        scale(base, 0.9)
    } else {
        base
    }
}

/// The 3D parts of a landmark, in the object's frame: `u` across its width, `v` from its back
/// (against the wall) to its front, both in 0..1.
fn object_parts(o: &Object) -> Vec<Part> {
    use Category::*;
    let main = rgbf(o.colour.rgb());
    let dim = scale(main, 0.78);
    let b = |u0: f32, u1: f32, v0: f32, v1: f32, z0: f32, z1: f32, rgb: [f32; 3]| {
        let (w, d) = (o.x1 - o.x0, o.y1 - o.y0);
        let (x0, y0, x1, y1) = match o.facing {
            0 => (o.x0 + v0 * w, o.y0 + u0 * d, o.x0 + v1 * w, o.y0 + u1 * d),
            1 => (o.x0 + u0 * w, o.y0 + v0 * d, o.x0 + u1 * w, o.y0 + v1 * d),
            2 => (o.x1 - v1 * w, o.y0 + u0 * d, o.x1 - v0 * w, o.y0 + u1 * d),
            _ => (o.x0 + u0 * w, o.y1 - v1 * d, o.x0 + u1 * w, o.y1 - v0 * d),
        };
        part(Shape::Box { x0, y0, x1, y1 }, z0, z1, rgb, o.category)
    };
    let (cx, cy) = o.centre();
    let r = (o.x1 - o.x0).min(o.y1 - o.y0) * 0.5;
    let cyl = |rr: f32, z0: f32, z1: f32, rgb: [f32; 3]| {
        part(Shape::Cylinder { cx, cy, r: rr }, z0, z1, rgb, o.category)
    };
    match o.category {
        Sofa => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.45, main),
            b(0.0, 1.0, 0.0, 0.25, 0.0, 0.9, dim),
            b(0.0, 0.08, 0.0, 1.0, 0.0, 0.65, dim),
            b(0.92, 1.0, 0.0, 1.0, 0.0, 0.65, dim),
        ],
        Table => {
            let mut v = vec![b(0.0, 1.0, 0.0, 1.0, 0.70, 0.78, main)];
            for (u, w) in [(0.0, 0.08), (0.92, 1.0)] {
                for (p, q) in [(0.0, 0.1), (0.9, 1.0)] {
                    v.push(b(u, w, p, q, 0.0, 0.70, dim));
                }
            }
            v
        }
        Bed => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.5, main),
            b(0.0, 1.0, 0.0, 0.05, 0.0, 1.05, FRAME_RGB),
            b(0.1, 0.9, 0.06, 0.22, 0.5, 0.62, WHITE_RGB),
        ],
        Plant => vec![cyl(r * 0.55, 0.0, 0.38, POT_RGB), cyl(r, 0.38, 1.25, main)],
        Fridge => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 1.85, main),
            b(0.0, 1.0, 0.98, 1.0, 1.2, 1.24, DARK_RGB),
        ],
        Tv => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.5, FRAME_RGB),
            b(0.05, 0.95, 0.35, 0.55, 0.55, 1.3, main),
            b(0.1, 0.9, 0.55, 0.6, 0.62, 1.23, DARK_RGB),
        ],
        Shelf => {
            let mut v = vec![b(0.0, 1.0, 0.0, 1.0, 0.0, 1.9, main)];
            for k in 0..4 {
                let z = 0.35 + 0.42 * k as f32;
                v.push(b(0.04, 0.96, 0.96, 1.0, z, z + 0.3, DARK_RGB));
            }
            v
        }
        Stairs => (0..7)
            .map(|k| {
                let (v0, v1) = (k as f32 / 7.0, (k + 1) as f32 / 7.0);
                let rgb = if k % 2 == 0 { main } else { dim };
                b(0.0, 1.0, v0, v1, 0.0, 0.3 * (7 - k) as f32, rgb)
            })
            .collect(),
        Chair => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.42, 0.48, main),
            b(0.0, 1.0, 0.0, 0.12, 0.48, 0.95, main),
            b(0.0, 0.12, 0.0, 0.12, 0.0, 0.42, dim),
            b(0.88, 1.0, 0.0, 0.12, 0.0, 0.42, dim),
            b(0.0, 0.12, 0.88, 1.0, 0.0, 0.42, dim),
            b(0.88, 1.0, 0.88, 1.0, 0.0, 0.42, dim),
        ],
        Lamp => vec![cyl(0.03, 0.0, 1.4, DARK_RGB), cyl(r, 1.35, 1.7, main)],
        Toilet => vec![
            b(0.15, 0.85, 0.3, 1.0, 0.0, 0.42, main),
            b(0.0, 1.0, 0.0, 0.3, 0.0, 0.8, main),
        ],
        Sink => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.85, main),
            b(0.12, 0.88, 0.2, 0.9, 0.85, 0.9, WHITE_RGB),
        ],
        Bathtub => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.5, main),
            b(0.1, 0.9, 0.08, 0.92, 0.5, 0.56, WHITE_RGB),
        ],
        Desk => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.72, 0.78, main),
            b(0.0, 0.06, 0.0, 1.0, 0.0, 0.72, dim),
            b(0.94, 1.0, 0.0, 1.0, 0.0, 0.72, dim),
        ],
        Wardrobe => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 2.0, main),
            b(0.49, 0.51, 0.97, 1.0, 0.1, 1.9, DARK_RGB),
        ],
        Oven => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.9, main),
            b(0.15, 0.85, 0.97, 1.0, 0.2, 0.6, DARK_RGB),
        ],
        Piano => vec![
            b(0.0, 1.0, 0.0, 0.55, 0.0, 1.25, main),
            b(0.0, 1.0, 0.55, 1.0, 0.7, 0.8, WHITE_RGB),
            b(0.0, 0.08, 0.9, 1.0, 0.0, 0.7, main),
            b(0.92, 1.0, 0.9, 1.0, 0.0, 0.7, main),
        ],
        Armchair => vec![
            b(0.15, 0.85, 0.0, 1.0, 0.0, 0.45, main),
            b(0.0, 1.0, 0.0, 0.25, 0.0, 0.95, dim),
            b(0.0, 0.15, 0.0, 1.0, 0.0, 0.65, dim),
            b(0.85, 1.0, 0.0, 1.0, 0.0, 0.65, dim),
        ],
        Washer => vec![
            b(0.0, 1.0, 0.0, 1.0, 0.0, 0.85, main),
            b(0.2, 0.8, 0.97, 1.0, 0.2, 0.62, DARK_RGB),
        ],
        Treadmill => vec![
            b(0.0, 1.0, 0.2, 1.0, 0.0, 0.2, main),
            b(0.0, 0.1, 0.0, 0.2, 0.0, 1.3, DARK_RGB),
            b(0.9, 1.0, 0.0, 0.2, 0.0, 1.3, DARK_RGB),
            b(0.0, 1.0, 0.0, 0.2, 1.1, 1.3, main),
        ],
    }
}

fn part(shape: Shape, z0: f32, z1: f32, rgb: [f32; 3], category: Category) -> Part {
    let (bx, by, br) = match shape {
        Shape::Box { x0, y0, x1, y1 } => (
            (x0 + x1) * 0.5,
            (y0 + y1) * 0.5,
            0.5 * ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt(),
        ),
        Shape::Cylinder { cx, cy, r } => (cx, cy, r),
    };
    Part {
        shape,
        z0,
        z1,
        rgb,
        label: Label::Object(category),
        object: 0,
        bx,
        by,
        br,
    }
}
