//! Randomised rooms: a family of box rooms a room-agnostic network is pretrained on
//! (`blimp dataset --random-rooms N`). [`RoomFamily::sample`] draws one room from a seed: its
//! size, the colour and texture of every surface, posters, doors and windows on the walls,
//! ceiling lights, furniture and people, all within the ranges of the family. The flight area
//! stays the blimp's (3 m square by default), so every room's frame is the frame the network
//! regresses in.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::room::{
    BoxObject, Light, Panel, Person, Rgb, Room, RoomError, Surface, Texture, WallId, Walls,
};

/// The ranges a random room is drawn from. Each `[lo, hi]` pair is inclusive of `lo` and
/// exclusive of `hi`; lengths in metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoomFamily {
    /// Room length along x (north), m.
    pub length_m: [f64; 2],
    /// Room width along y (east), m; never more than the length.
    pub width_m: [f64; 2],
    /// Room height, m.
    pub height_m: [f64; 2],
    /// Side of the square flight area in the middle, m (fixed: the network's output range).
    pub flight_area_m: f64,
    /// Ambient light fraction.
    pub ambient: [f32; 2],
    /// Panels (posters, doors, windows, boards) per wall.
    pub panels_per_wall: [usize; 2],
    /// Pieces of furniture (boxes, some raised) between the flight area and the walls.
    pub furniture: [usize; 2],
    /// People standing in the room (scene variations add more).
    pub people: [usize; 2],
}

impl Default for RoomFamily {
    fn default() -> Self {
        Self {
            length_m: [4.5, 8.0],
            width_m: [4.0, 7.0],
            height_m: [2.4, 3.6],
            flight_area_m: 3.0,
            ambient: [0.2, 0.5],
            panels_per_wall: [0, 4],
            furniture: [0, 7],
            people: [0, 2],
        }
    }
}

impl RoomFamily {
    /// Checks the ranges (every room they allow must hold the flight area with 0.4 m to spare).
    pub fn validate(&self) -> Result<(), RoomError> {
        let bad = |what: &str, why| {
            Err(RoomError::Invalid {
                what: format!("room family {what}"),
                why,
            })
        };
        for (what, [lo, hi]) in [
            ("length_m", self.length_m),
            ("width_m", self.width_m),
            ("height_m", self.height_m),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
                return bad(what, "needs 0 < lo <= hi");
            }
        }
        if !(self.flight_area_m.is_finite() && self.flight_area_m > 0.0) {
            return bad("flight_area_m", "must be > 0");
        }
        if self.width_m[0] < self.flight_area_m + 0.8 || self.length_m[0] < self.width_m[0] {
            return bad(
                "width_m",
                "the smallest room must hold the flight area with 0.4 m to spare, and length >= width",
            );
        }
        if self.height_m[0] < 2.2 {
            return bad(
                "height_m",
                "must be at least 2.2 m (the blimp flies up to 2.5 m)",
            );
        }
        let [a, b] = self.ambient;
        if !(0.0..=1.0).contains(&a) || !(0.0..=1.0).contains(&b) || a > b {
            return bad("ambient", "needs 0 <= lo <= hi <= 1");
        }
        for (what, [lo, hi]) in [
            ("panels_per_wall", self.panels_per_wall),
            ("furniture", self.furniture),
            ("people", self.people),
        ] {
            if lo > hi || hi > 32 {
                return bad(what, "needs lo <= hi <= 32");
            }
        }
        Ok(())
    }

    /// The room of `seed`: a pure function of the family and the seed. The room is named
    /// `random room <seed>` and passes [`Room::validate`].
    pub fn sample(&self, seed: u64) -> Room {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a0d_f0f1_1e5e_ed00);
        let length_m = range(&mut rng, self.length_m);
        let width_m = range(&mut rng, self.width_m).min(length_m);
        let height_m = range(&mut rng, self.height_m);
        let [a0, a1] = self.ambient;
        let ambient = if a1 > a0 { rng.gen_range(a0..a1) } else { a0 };
        let floor = Surface {
            colour: colour(&mut rng, [0.08, 0.7], [0.0, 0.6]),
            texture: texture(
                &mut rng,
                &["planks", "tiles", "noise", "checker", "flat"],
                0.5,
            ),
        };
        let ceiling = Surface {
            colour: colour(&mut rng, [0.55, 0.9], [0.0, 0.15]),
            texture: texture(&mut rng, &["tiles", "flat", "noise"], 0.15),
        };
        let wall = |rng: &mut ChaCha8Rng| Surface {
            colour: colour(rng, [0.15, 0.85], [0.0, 0.7]),
            texture: texture(
                rng,
                &[
                    "flat", "flat", "noise", "stripes", "bricks", "tiles", "planks", "checker",
                ],
                0.5,
            ),
        };
        let walls = Walls {
            north: wall(&mut rng),
            south: wall(&mut rng),
            east: wall(&mut rng),
            west: wall(&mut rng),
        };
        let mut room = Room {
            name: format!("random room {seed}"),
            length_m,
            width_m,
            height_m,
            flight_area_m: self.flight_area_m,
            ambient,
            floor,
            ceiling,
            walls,
            panels: Vec::new(),
            lights: Vec::new(),
            boxes: Vec::new(),
            people: Vec::new(),
        };
        for id in [WallId::North, WallId::South, WallId::East, WallId::West] {
            let n = count(&mut rng, self.panels_per_wall);
            room.panels.extend(panels(&mut rng, &room, id, n));
        }
        room.lights = lights(&mut rng, &room);
        let n = count(&mut rng, self.furniture);
        room.boxes = furniture(&mut rng, &room, n);
        let n = count(&mut rng, self.people);
        room.people = people(&mut rng, &room, n);
        room
    }
}

fn range(rng: &mut ChaCha8Rng, [lo, hi]: [f64; 2]) -> f64 {
    if hi > lo { rng.gen_range(lo..hi) } else { lo }
}

fn count(rng: &mut ChaCha8Rng, [lo, hi]: [usize; 2]) -> usize {
    rng.gen_range(lo..=hi)
}

/// A colour of random hue with value in `v` and saturation in `s` (HSV), as linear RGB.
fn colour(rng: &mut ChaCha8Rng, v: [f32; 2], s: [f32; 2]) -> Rgb {
    let h = rng.gen_range(0.0..6.0f32);
    let s = rng.gen_range(s[0]..s[1]);
    let v = rng.gen_range(v[0]..v[1]);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

/// A texture of one of `kinds`, contrast up to `max_contrast`.
fn texture(rng: &mut ChaCha8Rng, kinds: &[&str], max_contrast: f32) -> Texture {
    let kind = kinds[rng.gen_range(0..kinds.len())];
    let contrast = rng.gen_range(0.05..max_contrast.max(0.06));
    match kind {
        "checker" => Texture::Checker {
            scale_m: rng.gen_range(0.05..0.5),
            contrast,
        },
        "stripes" => Texture::Stripes {
            scale_m: rng.gen_range(0.04..0.4),
            contrast,
            vertical: rng.gen_bool(0.5),
        },
        "planks" => Texture::Planks {
            scale_m: rng.gen_range(0.1..0.35),
            contrast,
        },
        "bricks" => Texture::Bricks {
            scale_m: rng.gen_range(0.06..0.2),
            contrast,
        },
        "noise" => Texture::Noise {
            scale_m: rng.gen_range(0.03..0.8),
            contrast,
        },
        "tiles" => Texture::Tiles {
            scale_m: rng.gen_range(0.2..0.7),
            contrast,
        },
        _ => Texture::Flat,
    }
}

/// Up to `n` non-overlapping panels on wall `id`: posters, boards, doors and windows.
fn panels(rng: &mut ChaCha8Rng, room: &Room, id: WallId, n: usize) -> Vec<Panel> {
    let along = match id {
        WallId::North | WallId::South => room.width_m,
        WallId::East | WallId::West => room.length_m,
    };
    let mut out: Vec<Panel> = Vec::new();
    for k in 0..n {
        // Draw every number whatever the kind, so one panel's kind does not shift the others'.
        let kind = rng.gen_range(0..10u32);
        let (w, h, bottom) = (
            rng.gen_range(0.35..2.0f64),
            rng.gen_range(0.35..1.4f64),
            rng.gen_range(0.5..1.4f64),
        );
        let centre = rng.gen_range(-along / 2.0 + 0.3..along / 2.0 - 0.3);
        let look = colour(rng, [0.1, 0.95], [0.0, 0.9]);
        let tex = texture(rng, &["flat", "noise", "stripes", "checker", "noise"], 0.9);
        let (name, width_m, height_m, bottom_m, surface, emissive) = match kind {
            0 => (
                "door",
                0.9,
                2.05f64.min(room.height_m - 0.2),
                0.0,
                Surface {
                    colour: colour(rng, [0.2, 0.7], [0.1, 0.6]),
                    texture: Texture::Planks {
                        scale_m: 0.3,
                        contrast: 0.3,
                    },
                },
                false,
            ),
            1 | 2 => {
                let glow = rng.gen_range(1.2..2.0f32);
                (
                    "window",
                    w.max(0.6),
                    h.max(0.8),
                    bottom.min(1.0),
                    Surface {
                        colour: [glow * 0.9, glow, glow * 1.1],
                        texture: Texture::Flat,
                    },
                    true,
                )
            }
            3 => (
                "board",
                w.max(1.0),
                h.max(0.8),
                0.9,
                Surface {
                    colour: colour(rng, [0.8, 0.95], [0.0, 0.05]),
                    texture: Texture::Flat,
                },
                false,
            ),
            _ => (
                "poster",
                w.min(1.2),
                h.min(1.0),
                bottom,
                Surface {
                    colour: look,
                    texture: tex,
                },
                false,
            ),
        };
        let width_m = width_m.min(along - 0.6);
        let centre_m = centre.clamp(-along / 2.0 + width_m / 2.0, along / 2.0 - width_m / 2.0);
        let height_m = height_m.min(room.height_m - bottom_m - 0.1);
        let overlaps = out.iter().any(|p| {
            (p.centre_m - centre_m).abs() < (p.width_m + width_m) / 2.0 + 0.05
                && p.bottom_m < bottom_m + height_m
                && bottom_m < p.bottom_m + p.height_m
        });
        if overlaps || height_m <= 0.1 {
            continue;
        }
        out.push(Panel {
            name: format!("{name} {k}"),
            wall: id,
            centre_m,
            bottom_m,
            width_m,
            height_m,
            surface,
            emissive,
        });
    }
    out
}

/// A grid of one to three by one to two ceiling lights.
fn lights(rng: &mut ChaCha8Rng, room: &Room) -> Vec<Light> {
    let (nx, ny) = (rng.gen_range(1..=3usize), rng.gen_range(1..=2usize));
    let intensity = rng.gen_range(0.8..1.6f32);
    let (length_m, width_m) = (rng.gen_range(0.4..1.4f64), rng.gen_range(0.2..0.6f64));
    let mut out = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            out.push(Light {
                x_m: room.length_m * ((i as f64 + 0.5) / nx as f64 - 0.5),
                y_m: room.width_m * ((j as f64 + 0.5) / ny as f64 - 0.5),
                length_m,
                width_m,
                intensity,
            });
        }
    }
    out
}

/// `n` pieces of furniture between the flight area (kept clear by 0.2 m) and the walls:
/// cabinets, shelves, crates, sofas and tables (a raised top).
fn furniture(rng: &mut ChaCha8Rng, room: &Room, n: usize) -> Vec<BoxObject> {
    let [hx, hy] = room.half_extent_m();
    let clear = room.flight_area_m / 2.0 + 0.2;
    let mut out: Vec<BoxObject> = Vec::new();
    for k in 0..n {
        let size = [
            rng.gen_range(0.3..1.8f64),
            rng.gen_range(0.3..1.2f64),
            rng.gen_range(0.3..2.0f64),
        ];
        let table = rng.gen_bool(0.25);
        let (x, y) = (rng.gen_range(-hx..hx), rng.gen_range(-hy..hy));
        let surface = Surface {
            colour: colour(rng, [0.1, 0.85], [0.0, 0.8]),
            texture: texture(rng, &["flat", "noise", "stripes", "planks"], 0.5),
        };
        let (optional, movable) = (rng.gen_bool(0.4), rng.gen_bool(0.5));
        let (sx, sy) = (size[0].min(2.0 * hx - 0.2), size[1].min(2.0 * hy - 0.2));
        let cx = x.clamp(-hx + sx / 2.0 + 0.05, hx - sx / 2.0 - 0.05);
        let cy = y.clamp(-hy + sy / 2.0 + 0.05, hy - sy / 2.0 - 0.05);
        let in_area = (cx.abs() - sx / 2.0) < clear && (cy.abs() - sy / 2.0) < clear;
        let collides = out.iter().any(|b| {
            (b.centre_m[0] - cx).abs() < (b.size_m[0] + sx) / 2.0
                && (b.centre_m[1] - cy).abs() < (b.size_m[1] + sy) / 2.0
        });
        if in_area || collides {
            continue;
        }
        let (height, bottom_m) = if table {
            (0.04, 0.7)
        } else {
            (size[2].min(room.height_m - 0.3), 0.0)
        };
        out.push(BoxObject {
            group: format!("furniture {k}"),
            centre_m: [cx, cy],
            size_m: [sx, sy, height],
            bottom_m,
            surface,
            optional,
            movable,
        });
    }
    out
}

/// `n` people standing between the flight area and the walls.
fn people(rng: &mut ChaCha8Rng, room: &Room, n: usize) -> Vec<Person> {
    let [hx, hy] = room.half_extent_m();
    let clear = room.flight_area_m / 2.0 + 0.3;
    let mut out = Vec::new();
    for _ in 0..n * 20 {
        if out.len() == n {
            break;
        }
        let (x_m, y_m) = (
            rng.gen_range(-hx + 0.3..hx - 0.3),
            rng.gen_range(-hy + 0.3..hy - 0.3),
        );
        let (height_m, colour) = (
            rng.gen_range(1.55..1.92),
            colour(rng, [0.05, 0.9], [0.0, 0.9]),
        );
        if x_m.abs() < clear && y_m.abs() < clear {
            continue;
        }
        out.push(Person {
            x_m,
            y_m,
            height_m,
            radius_m: 0.2,
            colour,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_rooms_are_valid_seeded_and_different() {
        let family = RoomFamily::default();
        family.validate().expect("default family");
        let rooms: Vec<Room> = (0..200).map(|s| family.sample(s)).collect();
        for r in &rooms {
            r.validate().expect("a sampled room validates");
            assert!(r.width_m <= r.length_m);
            assert!((family.length_m[0]..family.length_m[1]).contains(&r.length_m));
            assert!(r.height_m >= family.height_m[0]);
            let clear = r.flight_area_m / 2.0;
            for b in &r.boxes {
                let near_x = b.centre_m[0].abs() - b.size_m[0] / 2.0;
                let near_y = b.centre_m[1].abs() - b.size_m[1] / 2.0;
                assert!(
                    near_x >= clear || near_y >= clear,
                    "{} in the flight area",
                    r.name
                );
            }
        }
        assert_eq!(family.sample(7), rooms[7], "a pure function of the seed");
        assert_ne!(rooms[7], rooms[8]);
        assert!(rooms.iter().any(|r| r.panels.iter().any(|p| p.emissive)));
        assert!(rooms.iter().any(|r| !r.boxes.is_empty()));
        let round = Room::from_toml(&rooms[3].to_toml()).expect("a random room as a room file");
        assert_eq!(round, rooms[3]);
    }

    #[test]
    fn impossible_families_are_refused() {
        let small = RoomFamily {
            width_m: [3.2, 4.0],
            ..RoomFamily::default()
        };
        assert!(small.validate().is_err());
        let inverted = RoomFamily {
            height_m: [3.0, 2.5],
            ..RoomFamily::default()
        };
        assert!(inverted.validate().is_err());
    }
}
