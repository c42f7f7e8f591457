//! Top-down maps for people (rooms with their names, doorways, objects, the agent's path, the
//! reference path, start and goal) and PNG encoding.

use crate::action::Pose;
use crate::world::{Material, World};
use crate::SimError;

/// Pixels per grid cell on the map.
const PX: usize = 4;

/// What to draw over the house.
#[derive(Clone, Debug, Default)]
pub struct MapOverlay {
    pub reference_path: Vec<(f32, f32)>,
    pub agent_path: Vec<(f32, f32)>,
    pub start: Option<Pose>,
    pub agent: Option<Pose>,
    pub goal: Option<(f32, f32)>,
    /// Success radius drawn around the goal, metres.
    pub goal_radius: f32,
}

/// An RGB raster image.
#[derive(Clone, Debug)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Image {
    fn new(width: usize, height: usize, rgb: [u8; 3]) -> Image {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&rgb);
        }
        Image {
            width,
            height,
            data,
        }
    }

    fn set(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&rgb);
        }
    }

    fn disc(&mut self, cx: f32, cy: f32, r: f32, rgb: [u8; 3]) {
        let ri = r.ceil() as i64;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                if ((dx * dx + dy * dy) as f32) <= r * r {
                    self.set(cx as i64 + dx, cy as i64 + dy, rgb);
                }
            }
        }
    }

    fn line(&mut self, a: (f32, f32), b: (f32, f32), width: f32, rgb: [u8; 3]) {
        let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        let n = len.ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f32 / n as f32;
            self.disc(a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t, width, rgb);
        }
    }

    pub fn to_png(&self) -> Result<Vec<u8>, SimError> {
        encode_png(self.width as u32, self.height as u32, &self.data)
    }

    /// Places images side by side (top-aligned) with a gap.
    pub fn hstack(images: &[Image], gap: usize) -> Image {
        let width =
            images.iter().map(|i| i.width).sum::<usize>() + gap * images.len().saturating_sub(1);
        let height = images.iter().map(|i| i.height).max().unwrap_or(0);
        let mut out = Image::new(width.max(1), height.max(1), [255, 255, 255]);
        let mut x0 = 0;
        for img in images {
            for y in 0..img.height {
                let src = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
                let o = (y * out.width + x0) * 3;
                out.data[o..o + src.len()].copy_from_slice(src);
            }
            x0 += img.width + gap;
        }
        out
    }

    pub fn from_frame(frame: &crate::render::Frame) -> Image {
        Image {
            width: frame.width as usize,
            height: frame.height as usize,
            data: frame.data.clone(),
        }
    }
}

/// Draws the house and the overlay. North (+y) is up.
pub fn top_down(world: &World, overlay: &MapOverlay) -> Image {
    let (w, h) = world.grid_size();
    let mut img = Image::new(w * PX, h * PX, [255, 255, 255]);
    let to_px = |x: f32, y: f32| {
        (
            x / crate::house::CELL * PX as f32,
            (h as f32 - y / crate::house::CELL) * PX as f32,
        )
    };
    for cy in 0..h {
        for cx in 0..w {
            let rgb = match world.cells[cy * w + cx] {
                Material::Floor(r) => lighten(world.house.rooms[r as usize].floor_rgb, 0.55),
                Material::Door(_) => [200, 170, 120],
                Material::Wall => [30, 30, 30],
                Material::Frame => [110, 70, 40],
            };
            let rgb = if world.occupied[cy * w + cx] {
                [120, 120, 120]
            } else {
                rgb
            };
            for py in 0..PX {
                for px in 0..PX {
                    img.set((cx * PX + px) as i64, ((h - 1 - cy) * PX + py) as i64, rgb);
                }
            }
        }
    }
    for o in &world.house.objects {
        let (ax, ay) = to_px(o.x0, o.y1);
        let (bx, by) = to_px(o.x1, o.y0);
        let rgb = o.colour.rgb();
        for y in ay as i64..by as i64 {
            for x in ax as i64..bx as i64 {
                let edge =
                    x == ax as i64 || y == ay as i64 || x == bx as i64 - 1 || y == by as i64 - 1;
                img.set(x, y, if edge { [0, 0, 0] } else { rgb });
            }
        }
    }
    for room in &world.house.rooms {
        let (cx, cy) = room.centre();
        let (px, py) = to_px(cx, cy);
        let room_px = (room.x1 - room.x0) as usize * PX;
        let name = room.kind.name();
        let scale = if name.len() * 12 + 8 <= room_px { 2 } else { 1 };
        text(&mut img, name, px, py, scale, [40, 40, 40]);
    }
    if let Some(g) = overlay.goal {
        let (gx, gy) = to_px(g.0, g.1);
        let r = overlay.goal_radius / crate::house::CELL * PX as f32;
        let n = (r * 6.0).max(16.0) as usize;
        for i in 0..n {
            let a = i as f32 / n as f32 * std::f32::consts::TAU;
            img.disc(gx + r * a.cos(), gy + r * a.sin(), 0.8, [220, 40, 40]);
        }
    }
    for (path, rgb) in [
        (&overlay.reference_path, [40, 90, 230]),
        (&overlay.agent_path, [245, 140, 0]),
    ] {
        for seg in path.windows(2) {
            img.line(
                to_px(seg[0].0, seg[0].1),
                to_px(seg[1].0, seg[1].1),
                1.2,
                rgb,
            );
        }
    }
    if let Some(s) = overlay.start {
        let (x, y) = to_px(s.x, s.y);
        img.disc(x, y, 6.0, [20, 170, 40]);
    }
    if let Some(g) = overlay.goal {
        let (x, y) = to_px(g.0, g.1);
        img.disc(x, y, 6.0, [220, 30, 30]);
    }
    if let Some(a) = overlay.agent {
        let (x, y) = to_px(a.x, a.y);
        img.disc(x, y, 5.0, [0, 0, 0]);
        let (dx, dy) = a.dir();
        img.line((x, y), (x + dx * 14.0, y - dy * 14.0), 1.5, [0, 0, 0]);
    }
    img
}

fn lighten(c: [u8; 3], t: f32) -> [u8; 3] {
    let l = |v: u8| (v as f32 + (255.0 - v as f32) * t) as u8;
    [l(c[0]), l(c[1]), l(c[2])]
}

/// Centred text in a 5x7 bitmap font, scaled `scale` times.
fn text(img: &mut Image, s: &str, cx: f32, cy: f32, scale: i64, rgb: [u8; 3]) {
    let width = s.len() as i64 * 6 * scale;
    let (x0, y0) = (cx as i64 - width / 2, cy as i64 - 7 * scale / 2);
    for (k, ch) in s.chars().enumerate() {
        let glyph = glyph(ch.to_ascii_uppercase());
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            img.set(
                                x0 + (k as i64 * 6 + col) * scale + sx,
                                y0 + row as i64 * scale + sy,
                                rgb,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        _ => [0; 7],
    }
}

/// Encodes 8-bit RGB pixels (`height * width * 3` bytes) as PNG.
pub fn encode_png(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, SimError> {
    let expected = width as usize * height as usize * 3;
    if rgb.len() != expected {
        return Err(SimError::Image(format!(
            "{width}x{height} RGB needs {expected} bytes, got {}",
            rgb.len()
        )));
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .map_err(|e| SimError::Image(e.to_string()))?;
        w.write_image_data(rgb)
            .map_err(|e| SimError::Image(e.to_string()))?;
    }
    Ok(out)
}

/// The longest side of an image [`decode_png`] accepts, in pixels.
pub const MAX_PNG_SIDE: u32 = 4096;

/// Decodes an 8-bit RGB, RGBA or grayscale PNG into an RGB frame (alpha is dropped). The size
/// is checked against [`MAX_PNG_SIDE`] before any pixel buffer is allocated.
pub fn decode_png(bytes: &[u8]) -> Result<crate::render::Frame, SimError> {
    let bad = |m: String| SimError::Image(format!("PNG: {m}"));
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .map_err(|e| bad(e.to_string()))?;
    let (w, h) = (reader.info().width, reader.info().height);
    if w == 0 || h == 0 || w > MAX_PNG_SIDE || h > MAX_PNG_SIDE {
        return Err(bad(format!(
            "{w}x{h} is not a usable frame size (1 to {MAX_PNG_SIDE} a side)"
        )));
    }
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(e.to_string()))?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(bad(format!("bit depth {:?} (need 8)", info.bit_depth)));
    }
    let px = (info.width * info.height) as usize;
    let data = match info.color_type {
        png::ColorType::Rgb => buf[..px * 3].to_vec(),
        png::ColorType::Rgba => buf[..px * 4]
            .chunks_exact(4)
            .flat_map(|c| [c[0], c[1], c[2]])
            .collect(),
        png::ColorType::Grayscale => buf[..px].iter().flat_map(|&g| [g, g, g]).collect(),
        other => {
            return Err(bad(format!(
                "colour type {other:?} (need RGB, RGBA or grayscale)"
            )))
        }
    };
    Ok(crate::render::Frame {
        width: info.width,
        height: info.height,
        data,
    })
}
