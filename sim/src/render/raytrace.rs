//! The ray caster: one primary ray per pixel against the room box, the wall panels and the
//! furniture and people (culled per 16x16 tile by bounding spheres), shaded with ambient light
//! plus diffuse point lights at the ceiling lights, and a gamma curve to 8 bits. No shadows, no
//! reflections: the image only has to look like a room to a CNN, and it has to be fast.

use std::sync::OnceLock;

use image::RgbImage;

use super::camera::{CameraModel, Pose};
use super::room::{Rgb, Room, Surface, Texture, WallId};
use super::scene::SceneVariation;

const TILE: u32 = 16;
const WALLS: [WallId; 4] = [WallId::North, WallId::South, WallId::East, WallId::West];

#[derive(Clone, Copy)]
struct Tex {
    colour: Rgb,
    texture: Texture,
    salt: u32,
}

impl Tex {
    fn new(s: &Surface, salt: u32) -> Self {
        Self {
            colour: s.colour,
            texture: s.texture,
            salt,
        }
    }

    #[inline]
    fn albedo(&self, u: f32, v: f32) -> Rgb {
        let k = texture_factor(&self.texture, u, v, self.salt);
        [self.colour[0] * k, self.colour[1] * k, self.colour[2] * k]
    }
}

struct PanelC {
    u0: f32,
    u1: f32,
    v0: f32,
    v1: f32,
    tex: Tex,
    emissive: bool,
}

struct LightC {
    pos: [f32; 3],
    intensity: f32,
    rect: [f32; 4],
    on: bool,
}

enum Shape {
    Box {
        min: [f32; 3],
        max: [f32; 3],
    },
    Cylinder {
        x: f32,
        y: f32,
        r: f32,
        z_top: f32,
        z_bottom: f32,
    },
}

struct Object {
    shape: Shape,
    tex: Tex,
    centre: [f32; 3],
    radius: f32,
}

/// The room with one session's variation applied, in the renderer's terms.
struct Compiled {
    hx: f32,
    hy: f32,
    height: f32,
    floor: Tex,
    ceiling: Tex,
    walls: [Tex; 4],
    panels: [Vec<PanelC>; 4],
    lights: Vec<LightC>,
    objects: Vec<Object>,
    ambient: f32,
    tint: Rgb,
    window_gain: f32,
}

fn compile(room: &Room, scene: &SceneVariation) -> Compiled {
    let [hx, hy] = room.half_extent_m();
    let height = room.height_m as f32;
    let walls = [0, 1, 2, 3].map(|i| Tex::new(room.wall(WALLS[i]), 3 + i as u32));
    let mut panels: [Vec<PanelC>; 4] = Default::default();
    for (i, p) in room.panels.iter().enumerate() {
        let w = WALLS.iter().position(|w| *w == p.wall).unwrap_or(0);
        panels[w].push(PanelC {
            u0: (p.centre_m - p.width_m / 2.0) as f32,
            u1: (p.centre_m + p.width_m / 2.0) as f32,
            v0: p.bottom_m as f32,
            v1: (p.bottom_m + p.height_m) as f32,
            tex: Tex::new(&p.surface, 10 + i as u32),
            emissive: p.emissive,
        });
    }
    let lights = room
        .lights
        .iter()
        .enumerate()
        .map(|(i, l)| LightC {
            pos: [l.x_m as f32, l.y_m as f32, -height + 0.05],
            intensity: l.intensity,
            rect: [
                (l.x_m - l.length_m / 2.0) as f32,
                (l.x_m + l.length_m / 2.0) as f32,
                (l.y_m - l.width_m / 2.0) as f32,
                (l.y_m + l.width_m / 2.0) as f32,
            ],
            on: !scene.lights_off.contains(&i),
        })
        .collect();
    let mut objects = Vec::new();
    for (i, b) in room.boxes.iter().enumerate() {
        let g = room.group_of(i);
        if scene.absent.contains(&g) {
            continue;
        }
        let (dx, dy) = scene.shift_of(&g);
        let (cx, cy) = (b.centre_m[0] + dx, b.centre_m[1] + dy);
        let min = [
            (cx - b.size_m[0] / 2.0) as f32,
            (cy - b.size_m[1] / 2.0) as f32,
            -(b.bottom_m + b.size_m[2]) as f32,
        ];
        let max = [
            (cx + b.size_m[0] / 2.0) as f32,
            (cy + b.size_m[1] / 2.0) as f32,
            -b.bottom_m as f32,
        ];
        objects.push(bounded(
            Shape::Box { min, max },
            Tex::new(&b.surface, 100 + i as u32),
        ));
    }
    for p in room.people.iter().chain(&scene.people) {
        let (x, y, h, r) = (
            p.x_m as f32,
            p.y_m as f32,
            p.height_m as f32,
            p.radius_m as f32,
        );
        let flat = |colour: Rgb| Tex {
            colour,
            texture: Texture::Flat,
            salt: 0,
        };
        let legs = Shape::Cylinder {
            x,
            y,
            r: r * 0.8,
            z_top: -0.47 * h,
            z_bottom: 0.0,
        };
        let torso = Shape::Cylinder {
            x,
            y,
            r,
            z_top: -0.84 * h,
            z_bottom: -0.47 * h,
        };
        let head = Shape::Cylinder {
            x,
            y,
            r: r * 0.5,
            z_top: -h,
            z_bottom: -0.86 * h,
        };
        objects.push(bounded(legs, flat([0.12, 0.12, 0.18])));
        objects.push(bounded(torso, flat(p.colour)));
        objects.push(bounded(head, flat([0.78, 0.58, 0.46])));
    }
    let level = scene.light_level.max(0.0);
    Compiled {
        hx: hx as f32,
        hy: hy as f32,
        height,
        floor: Tex::new(&room.floor, 1),
        ceiling: Tex::new(&room.ceiling, 2),
        walls,
        panels,
        lights,
        objects,
        ambient: room.ambient,
        tint: scene.light_colour.map(|c| c * level),
        window_gain: 0.6 + 0.4 * level,
    }
}

fn bounded(shape: Shape, tex: Tex) -> Object {
    let (min, max) = match &shape {
        Shape::Box { min, max } => (*min, *max),
        Shape::Cylinder {
            x,
            y,
            r,
            z_top,
            z_bottom,
        } => ([x - r, y - r, *z_top], [x + r, y + r, *z_bottom]),
    };
    let centre = [
        (min[0] + max[0]) / 2.0,
        (min[1] + max[1]) / 2.0,
        (min[2] + max[2]) / 2.0,
    ];
    let radius =
        ((max[0] - min[0]).powi(2) + (max[1] - min[1]).powi(2) + (max[2] - min[2]).powi(2)).sqrt()
            / 2.0;
    Object {
        shape,
        tex,
        centre,
        radius,
    }
}

#[inline]
fn hash(i: i32, j: i32, salt: u32) -> f32 {
    let mut h = (i as u32).wrapping_mul(0x8da6_b343)
        ^ (j as u32).wrapping_mul(0xd816_3841)
        ^ salt.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0x00ff_ffff) as f32 / 16_777_216.0
}

#[inline]
fn value_noise(u: f32, v: f32, salt: u32) -> f32 {
    let (fu, fv) = (u.floor(), v.floor());
    let (i, j) = (fu as i32, fv as i32);
    let (a, b) = (u - fu, v - fv);
    let (a, b) = (a * a * (3.0 - 2.0 * a), b * b * (3.0 - 2.0 * b));
    let h00 = hash(i, j, salt);
    let h10 = hash(i.wrapping_add(1), j, salt);
    let h01 = hash(i, j.wrapping_add(1), salt);
    let h11 = hash(i.wrapping_add(1), j.wrapping_add(1), salt);
    let top = h00 + (h10 - h00) * a;
    let bottom = h01 + (h11 - h01) * a;
    top + (bottom - top) * b
}

/// The brightness factor of a texture at surface coordinates `(u, v)`, m.
#[inline]
fn texture_factor(t: &Texture, u: f32, v: f32, salt: u32) -> f32 {
    match *t {
        Texture::Flat => 1.0,
        Texture::Checker { scale_m, contrast } => {
            let k = (u / scale_m).floor() as i32 + (v / scale_m).floor() as i32;
            if k & 1 == 0 {
                1.0 + contrast
            } else {
                1.0 - contrast
            }
        }
        Texture::Stripes {
            scale_m,
            contrast,
            vertical,
        } => {
            let c = if vertical { u } else { v };
            if (c / scale_m).floor() as i32 & 1 == 0 {
                1.0 + contrast
            } else {
                1.0 - contrast
            }
        }
        Texture::Planks { scale_m, contrast } => {
            let x = u / scale_m;
            let k = x.floor();
            if x - k < 0.05 {
                return (1.0 - 1.5 * contrast).max(0.1);
            }
            let k = k as i32;
            // Plank ends every 1.2 m, staggered per plank.
            let e = v / 1.2 + hash(k, 7, salt);
            if e - e.floor() < 0.01 {
                return (1.0 - 1.5 * contrast).max(0.1);
            }
            let tone = (hash(k, e.floor() as i32, salt) - 0.5) * 1.2;
            let grain = value_noise(x * 8.0, v * 2.5, salt) - 0.5;
            1.0 + contrast * (tone + 0.5 * grain)
        }
        Texture::Bricks { scale_m, contrast } => {
            let y = v / scale_m;
            let row = y.floor();
            let off = if (row as i32) & 1 == 0 { 0.0 } else { 0.5 };
            let x = u / (2.0 * scale_m) + off;
            let col = x.floor();
            if y - row < 0.12 || x - col < 0.06 {
                1.0 + 0.7 * contrast
            } else {
                1.0 + contrast * (hash(col as i32, row as i32, salt) - 0.5) * 0.9
            }
        }
        Texture::Noise { scale_m, contrast } => {
            let (x, y) = (u / scale_m, v / scale_m);
            let n = 0.65 * value_noise(x, y, salt)
                + 0.35 * value_noise(2.0 * x + 7.3, 2.0 * y + 1.7, salt);
            1.0 + contrast * (2.0 * n - 1.0)
        }
        Texture::Tiles { scale_m, contrast } => {
            let (x, y) = (u / scale_m, v / scale_m);
            let (i, j) = (x.floor(), y.floor());
            if x - i < 0.03 || y - j < 0.03 {
                (1.0 - 2.0 * contrast).max(0.1)
            } else {
                1.0 + contrast * (hash(i as i32, j as i32, salt) - 0.5)
            }
        }
    }
}

fn gamma_lut() -> &'static [u8; 4096] {
    static LUT: OnceLock<[u8; 4096]> = OnceLock::new();
    LUT.get_or_init(|| {
        let mut lut = [0u8; 4096];
        for (i, v) in lut.iter_mut().enumerate() {
            *v = (255.0 * (i as f64 / 4095.0).powf(1.0 / 2.2) + 0.5) as u8;
        }
        lut
    })
}

#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

enum Hit {
    Floor,
    Ceiling,
    Wall(usize),
    Object(usize, [f32; 3]),
}

impl Compiled {
    #[inline]
    fn diffuse(&self, p: [f32; 3], n: [f32; 3]) -> f32 {
        let mut sum = self.ambient * (1.0 + 0.5 * n[2].max(0.0));
        for l in &self.lights {
            if !l.on {
                continue;
            }
            let d = [l.pos[0] - p[0], l.pos[1] - p[1], l.pos[2] - p[2]];
            let ndl = dot(n, d);
            if ndl > 0.0 {
                let d2 = dot(d, d);
                sum += l.intensity * ndl / (d2.sqrt() * (1.0 + 0.25 * d2));
            }
        }
        sum
    }

    #[inline]
    fn lit(&self, albedo: Rgb, p: [f32; 3], n: [f32; 3]) -> Rgb {
        let k = self.diffuse(p, n);
        [
            albedo[0] * self.tint[0] * k,
            albedo[1] * self.tint[1] * k,
            albedo[2] * self.tint[2] * k,
        ]
    }

    /// Radiance along the ray `o + t d`, given the tile's candidate objects.
    #[inline]
    fn trace(&self, o: [f32; 3], d: [f32; 3], candidates: &[usize]) -> Rgb {
        let inv = [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]];
        let tx = if d[0] > 0.0 {
            (self.hx - o[0]) * inv[0]
        } else {
            (-self.hx - o[0]) * inv[0]
        };
        let ty = if d[1] > 0.0 {
            (self.hy - o[1]) * inv[1]
        } else {
            (-self.hy - o[1]) * inv[1]
        };
        let tz = if d[2] > 0.0 {
            -o[2] * inv[2]
        } else {
            (-self.height - o[2]) * inv[2]
        };
        let (mut t, mut hit) = if tx <= ty && tx <= tz {
            (tx, Hit::Wall(if d[0] > 0.0 { 0 } else { 1 }))
        } else if ty <= tz {
            (ty, Hit::Wall(if d[1] > 0.0 { 2 } else { 3 }))
        } else if d[2] > 0.0 {
            (tz, Hit::Floor)
        } else {
            (tz, Hit::Ceiling)
        };
        for &i in candidates {
            let obj = &self.objects[i];
            match obj.shape {
                Shape::Box { min, max } => {
                    let mut near = f32::NEG_INFINITY;
                    let mut far = f32::INFINITY;
                    let mut axis = 0;
                    for a in 0..3 {
                        let t1 = (min[a] - o[a]) * inv[a];
                        let t2 = (max[a] - o[a]) * inv[a];
                        let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
                        if lo > near {
                            near = lo;
                            axis = a;
                        }
                        far = far.min(hi);
                    }
                    if near <= far && near > 1e-4 && near < t {
                        t = near;
                        let mut n = [0.0; 3];
                        n[axis] = if d[axis] > 0.0 { -1.0 } else { 1.0 };
                        hit = Hit::Object(i, n);
                    }
                }
                Shape::Cylinder {
                    x,
                    y,
                    r,
                    z_top,
                    z_bottom,
                } => {
                    let (ox, oy) = (o[0] - x, o[1] - y);
                    let a = d[0] * d[0] + d[1] * d[1];
                    let b = ox * d[0] + oy * d[1];
                    let c = ox * ox + oy * oy - r * r;
                    let disc = b * b - a * c;
                    if disc >= 0.0 && a > 1e-12 {
                        let ts = (-b - disc.sqrt()) / a;
                        let z = o[2] + ts * d[2];
                        if ts > 1e-4 && ts < t && z >= z_top && z <= z_bottom {
                            t = ts;
                            let p = [ox + ts * d[0], oy + ts * d[1]];
                            hit = Hit::Object(i, [p[0] / r, p[1] / r, 0.0]);
                            continue;
                        }
                    }
                    // The top cap, seen from above.
                    if d[2] > 0.0 && o[2] < z_top {
                        let tc = (z_top - o[2]) * inv[2];
                        let (px, py) = (ox + tc * d[0], oy + tc * d[1]);
                        if tc > 1e-4 && tc < t && px * px + py * py <= r * r {
                            t = tc;
                            hit = Hit::Object(i, [0.0, 0.0, -1.0]);
                        }
                    }
                }
            }
        }
        let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
        match hit {
            Hit::Floor => self.lit(self.floor.albedo(p[0], p[1]), p, [0.0, 0.0, -1.0]),
            Hit::Ceiling => {
                for l in &self.lights {
                    if p[0] >= l.rect[0]
                        && p[0] <= l.rect[1]
                        && p[1] >= l.rect[2]
                        && p[1] <= l.rect[3]
                    {
                        return if l.on {
                            self.tint.map(|c| c * 2.5)
                        } else {
                            self.lit([0.55; 3], p, [0.0, 0.0, 1.0])
                        };
                    }
                }
                self.lit(self.ceiling.albedo(p[0], p[1]), p, [0.0, 0.0, 1.0])
            }
            Hit::Wall(w) => {
                let (u, v) = (if w < 2 { p[1] } else { p[0] }, -p[2]);
                let n = match w {
                    0 => [-1.0, 0.0, 0.0],
                    1 => [1.0, 0.0, 0.0],
                    2 => [0.0, -1.0, 0.0],
                    _ => [0.0, 1.0, 0.0],
                };
                for panel in &self.panels[w] {
                    if u >= panel.u0 && u <= panel.u1 && v >= panel.v0 && v <= panel.v1 {
                        let a = panel.tex.albedo(u - panel.u0, v - panel.v0);
                        return if panel.emissive {
                            a.map(|c| c * self.window_gain)
                        } else {
                            self.lit(a, p, n)
                        };
                    }
                }
                self.lit(self.walls[w].albedo(u, v), p, n)
            }
            Hit::Object(i, n) => {
                let (u, v) = if n[2] != 0.0 {
                    (p[0], p[1])
                } else if n[0].abs() > n[1].abs() {
                    (p[1], -p[2])
                } else {
                    (p[0], -p[2])
                };
                self.lit(self.objects[i].tex.albedo(u, v), p, n)
            }
        }
    }
}

/// Renders the room (with one session's variation) from the camera at `pose`: a clean image,
/// no noise or glitches, `gain` the exposure (1 = nominal). A pure function of its arguments.
pub fn render_with_gain(
    room: &Room,
    scene: &SceneVariation,
    pose: &Pose,
    camera: &CameraModel,
    gain: f32,
) -> RgbImage {
    let c = compile(room, scene);
    let (w, h) = (camera.width_px, camera.height_px);
    let fr = camera.frame(pose);
    let f32v = |v: [f64; 3]| v.map(|x| x as f32);
    let (o, right, down, fwd) = (
        f32v(fr.origin),
        f32v(fr.right),
        f32v(fr.down),
        f32v(fr.forward),
    );
    let world = |r: [f64; 3]| -> [f32; 3] {
        let r = r.map(|x| x as f32);
        [
            r[0] * right[0] + r[1] * down[0] + r[2] * fwd[0],
            r[0] * right[1] + r[1] * down[1] + r[2] * fwd[1],
            r[0] * right[2] + r[1] * down[2] + r[2] * fwd[2],
        ]
    };
    let lut = gamma_lut();
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    let mut candidates = Vec::with_capacity(c.objects.len());
    let f = camera.focal_px() as f32;
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let k1 = camera.k1 as f32;
    for ty in (0..h).step_by(TILE as usize) {
        for tx in (0..w).step_by(TILE as usize) {
            let (x1, y1) = ((tx + TILE).min(w), (ty + TILE).min(h));
            // Cull: the tile's cone (axis through its centre, half-angle to its farthest corner).
            let axis = normalize(world(
                camera.ray_camera(f64::from(tx + x1) / 2.0, f64::from(ty + y1) / 2.0),
            ));
            let mut cos_half = 1.0f32;
            for (u, v) in [(tx, ty), (x1, ty), (tx, y1), (x1, y1)] {
                let corner = normalize(world(camera.ray_camera(f64::from(u), f64::from(v))));
                cos_half = cos_half.min(dot(axis, corner));
            }
            let half = cos_half.clamp(-1.0, 1.0).acos() * 1.02 + 0.002;
            candidates.clear();
            for (i, obj) in c.objects.iter().enumerate() {
                let v = [
                    obj.centre[0] - o[0],
                    obj.centre[1] - o[1],
                    obj.centre[2] - o[2],
                ];
                let dist = dot(v, v).sqrt();
                if dist <= obj.radius
                    || (dot(v, axis) / dist).clamp(-1.0, 1.0).acos()
                        <= half + (obj.radius / dist).asin()
                {
                    candidates.push(i);
                }
            }
            for py in ty..y1 {
                let dy = (py as f32 + 0.5 - cy) / f;
                for px in tx..x1 {
                    let dx = (px as f32 + 0.5 - cx) / f;
                    let s = 1.0 + k1 * (dx * dx + dy * dy);
                    let (rx, ry) = (dx * s, dy * s);
                    let d = [
                        rx * right[0] + ry * down[0] + fwd[0],
                        rx * right[1] + ry * down[1] + fwd[1],
                        rx * right[2] + ry * down[2] + fwd[2],
                    ];
                    let rgb = c.trace(o, d, &candidates);
                    let i = (py as usize * w as usize + px as usize) * 3;
                    for ch in 0..3 {
                        let v = (rgb[ch] * gain).clamp(0.0, 1.0);
                        buf[i + ch] = lut[(v * 4095.0) as usize];
                    }
                }
            }
        }
    }
    RgbImage::from_raw(w, h, buf).unwrap_or_else(|| RgbImage::new(w, h))
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = dot(v, v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}
