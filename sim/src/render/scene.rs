//! Scene variation between recording sessions, as in the paper: furniture moved or removed,
//! people standing around, the light level and colour changed, lights switched off.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::room::{Person, Rgb, Room};

/// How one session's room differs from the room file. [`SceneVariation::default`] is the room as
/// described.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneVariation {
    /// Overall light level (1 = as described; ambient and lights scale with it).
    pub light_level: f32,
    /// Colour of the light (white = `[1, 1, 1]`).
    pub light_colour: Rgb,
    /// Indices into the room's `lights` that are switched off.
    pub lights_off: Vec<usize>,
    /// Box groups removed from the room.
    pub absent: Vec<String>,
    /// Box groups moved on the floor.
    pub moved: Vec<Moved>,
    /// People added to the room's own.
    pub people: Vec<Person>,
}

/// A box group moved by `(dx_m, dy_m)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Moved {
    /// The group (see [`BoxObject::group`](super::room::BoxObject::group)).
    pub group: String,
    /// Shift along x, m.
    pub dx_m: f64,
    /// Shift along y, m.
    pub dy_m: f64,
}

impl Default for SceneVariation {
    fn default() -> Self {
        Self {
            light_level: 1.0,
            light_colour: [1.0; 3],
            lights_off: Vec::new(),
            absent: Vec::new(),
            moved: Vec::new(),
            people: Vec::new(),
        }
    }
}

impl SceneVariation {
    /// A random session's variation, a pure function of the room and `seed`: light level in
    /// [0.55, 1.35], a warm-to-cool tint, each light off with probability 0.1, each optional
    /// group absent with probability 0.25, each movable group moved up to 0.35 m with
    /// probability 0.5 (kept inside the room and off the flight area), and 0 to 3 people
    /// standing between the flight area and the walls.
    pub fn sample(room: &Room, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ce7_e5a1_7a11_0000);
        let light_level = rng.gen_range(0.55..1.35f32);
        let t = rng.gen_range(-1.0..1.0f32);
        let light_colour = [1.0 + 0.12 * t, 1.0 - 0.02 * t.abs(), 1.0 - 0.18 * t];
        let lights_off = (0..room.lights.len())
            .filter(|_| rng.gen_bool(0.1))
            .collect();
        let mut groups: Vec<(String, bool, bool)> = Vec::new();
        for (i, b) in room.boxes.iter().enumerate() {
            let g = room.group_of(i);
            match groups.iter_mut().find(|(name, _, _)| *name == g) {
                Some(entry) => {
                    entry.1 |= b.optional;
                    entry.2 |= b.movable;
                }
                None => groups.push((g, b.optional, b.movable)),
            }
        }
        let mut absent = Vec::new();
        let mut moved = Vec::new();
        for (g, optional, movable) in groups {
            // Draw every number whatever the flags, so one group's flags do not shift the others'.
            let gone = rng.gen_bool(0.25);
            let shift = rng.gen_bool(0.5);
            let (dx_m, dy_m) = (rng.gen_range(-0.35..0.35), rng.gen_range(-0.35..0.35));
            if optional && gone {
                absent.push(g);
            } else if movable && shift && group_fits(room, &g, dx_m, dy_m) {
                moved.push(Moved {
                    group: g,
                    dx_m,
                    dy_m,
                });
            }
        }
        let n = [0, 1, 1, 2, 2, 3][rng.gen_range(0..6usize)];
        let [hx, hy] = room.half_extent_m();
        let fa = room.flight_area_m / 2.0 + 0.3;
        let mut people = Vec::new();
        let mut tries = 0;
        while people.len() < n && tries < 100 {
            tries += 1;
            let (x_m, y_m) = (
                rng.gen_range(-hx + 0.3..hx - 0.3),
                rng.gen_range(-hy + 0.3..hy - 0.3),
            );
            let height_m = rng.gen_range(1.55..1.92);
            let colour = [
                rng.gen_range(0.05..0.9f32),
                rng.gen_range(0.05..0.9f32),
                rng.gen_range(0.05..0.9f32),
            ];
            if x_m.abs() < fa && y_m.abs() < fa {
                continue;
            }
            people.push(Person {
                x_m,
                y_m,
                height_m,
                radius_m: rng.gen_range(0.16..0.23),
                colour,
            });
        }
        Self {
            light_level,
            light_colour,
            lights_off,
            absent,
            moved,
            people,
        }
    }

    /// The shift of box group `group`, m (zero when it is not moved).
    pub fn shift_of(&self, group: &str) -> (f64, f64) {
        self.moved
            .iter()
            .find(|m| m.group == group)
            .map_or((0.0, 0.0), |m| (m.dx_m, m.dy_m))
    }
}

/// Whether the group's boxes stay in the room and off the flight area after the shift.
fn group_fits(room: &Room, group: &str, dx: f64, dy: f64) -> bool {
    let [hx, hy] = room.half_extent_m();
    let fa = room.flight_area_m / 2.0;
    room.boxes
        .iter()
        .enumerate()
        .filter(|(i, _)| room.group_of(*i) == group)
        .all(|(_, b)| {
            let (x0, x1) = (
                b.centre_m[0] + dx - b.size_m[0] / 2.0,
                b.centre_m[0] + dx + b.size_m[0] / 2.0,
            );
            let (y0, y1) = (
                b.centre_m[1] + dy - b.size_m[1] / 2.0,
                b.centre_m[1] + dy + b.size_m[1] / 2.0,
            );
            let inside = x0 >= -hx && x1 <= hx && y0 >= -hy && y1 <= hy;
            let off_area = x1 <= -fa || x0 >= fa || y1 <= -fa || y0 >= fa;
            inside && off_area
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_is_seeded_and_varies() {
        let room = Room::default();
        assert_eq!(
            SceneVariation::sample(&room, 7),
            SceneVariation::sample(&room, 7)
        );
        let all: Vec<_> = (0..20).map(|s| SceneVariation::sample(&room, s)).collect();
        assert!(all.iter().any(|v| !v.absent.is_empty()));
        assert!(all.iter().any(|v| !v.moved.is_empty()));
        assert!(all.iter().any(|v| !v.people.is_empty()));
        for v in &all {
            for p in &v.people {
                assert!(
                    p.x_m.abs() > 1.5 || p.y_m.abs() > 1.5,
                    "nobody stands in the flight area"
                );
            }
            for m in &v.moved {
                assert!(group_fits(&room, &m.group, m.dx_m, m.dy_m));
            }
        }
    }
}
