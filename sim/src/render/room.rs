//! The room model: a box room with textured walls, panels (door, windows, posters), ceiling
//! lights and furniture, described by a TOML file. [`Room::default`] is the room that ships
//! (`default_room.toml`, compiled in).

use serde::{Deserialize, Serialize};

/// The TOML text of the default room (6 m x 5 m x 3 m, the 3 m x 3 m flight area in the middle).
pub const DEFAULT_ROOM_TOML: &str = include_str!("default_room.toml");

/// A linear RGB colour, each channel in [0, 1] (emissive surfaces may exceed 1).
pub type Rgb = [f32; 3];

/// A box room centred on the flight area. Room frame: local NED, origin on the floor at the
/// centre of the flight area, x north along the room's length, y east, z down. The room spans
/// `x in [-length_m/2, length_m/2]`, `y in [-width_m/2, width_m/2]`, height `[0, height_m]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Room {
    /// A name for reports.
    #[serde(default)]
    pub name: String,
    /// Length along x (north), m.
    pub length_m: f64,
    /// Width along y (east), m.
    pub width_m: f64,
    /// Height, m.
    pub height_m: f64,
    /// Side of the square flight area in the middle, m (poses are sampled inside it).
    pub flight_area_m: f64,
    /// Ambient light (a fraction of full light reaching every surface), in [0, 1].
    #[serde(default = "default_ambient")]
    pub ambient: f32,
    /// The floor.
    pub floor: Surface,
    /// The ceiling.
    pub ceiling: Surface,
    /// The four walls.
    pub walls: Walls,
    /// Flat rectangles on the walls: door, windows, posters, boards.
    #[serde(default)]
    pub panels: Vec<Panel>,
    /// Rectangular ceiling lights (emissive panels that also light the room).
    #[serde(default)]
    pub lights: Vec<Light>,
    /// Furniture as axis-aligned boxes; boxes sharing a `group` move and vanish together.
    #[serde(default)]
    pub boxes: Vec<BoxObject>,
    /// People standing in the room (scene variations add more).
    #[serde(default)]
    pub people: Vec<Person>,
}

fn default_ambient() -> f32 {
    0.35
}

/// The four walls, named by the direction they face from the room's centre.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Walls {
    /// The wall at `x = +length_m/2`.
    pub north: Surface,
    /// The wall at `x = -length_m/2`.
    pub south: Surface,
    /// The wall at `y = +width_m/2`.
    pub east: Surface,
    /// The wall at `y = -width_m/2`.
    pub west: Surface,
}

/// Which wall.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WallId {
    /// `x = +length_m/2`.
    North,
    /// `x = -length_m/2`.
    South,
    /// `y = +width_m/2`.
    East,
    /// `y = -width_m/2`.
    West,
}

/// A surface's colour and procedural texture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Surface {
    /// Base colour (linear RGB).
    pub colour: Rgb,
    /// Procedural texture; none is a flat, textureless surface.
    #[serde(default)]
    pub texture: Texture,
}

/// A procedural texture, evaluated in surface coordinates (m). `contrast` in [0, 1] scales how
/// far the pattern moves the colour from its base.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Texture {
    /// No texture.
    #[default]
    Flat,
    /// A checkerboard of `scale_m` squares.
    Checker {
        /// Square side, m.
        scale_m: f32,
        /// Contrast in [0, 1].
        contrast: f32,
    },
    /// Stripes `scale_m` wide, vertical or horizontal.
    Stripes {
        /// Stripe width, m.
        scale_m: f32,
        /// Contrast in [0, 1].
        contrast: f32,
        /// Vertical stripes (else horizontal).
        #[serde(default)]
        vertical: bool,
    },
    /// Wooden planks `scale_m` wide with grain.
    Planks {
        /// Plank width, m.
        scale_m: f32,
        /// Contrast in [0, 1].
        contrast: f32,
    },
    /// Bricks `scale_m` high, twice as long, with mortar lines.
    Bricks {
        /// Brick height, m.
        scale_m: f32,
        /// Contrast in [0, 1].
        contrast: f32,
    },
    /// Smooth value noise with features about `scale_m` across (carpet, plaster, posters).
    Noise {
        /// Feature size, m.
        scale_m: f32,
        /// Contrast in [0, 1].
        contrast: f32,
    },
    /// Square tiles `scale_m` wide with grout lines.
    Tiles {
        /// Tile side, m.
        scale_m: f32,
        /// Contrast in [0, 1].
        contrast: f32,
    },
}

/// A rectangle on a wall (door, window, poster). `centre_m` is the position along the wall: the
/// y coordinate on the north and south walls, the x coordinate on the east and west walls.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Panel {
    /// A name for reports.
    #[serde(default)]
    pub name: String,
    /// The wall it hangs on.
    pub wall: WallId,
    /// Centre along the wall, m (see the type's docs).
    pub centre_m: f64,
    /// Height of its lower edge above the floor, m.
    pub bottom_m: f64,
    /// Width, m.
    pub width_m: f64,
    /// Height, m.
    pub height_m: f64,
    /// Colour and texture.
    pub surface: Surface,
    /// Emissive (a window in daylight, a screen): its colour is its radiance and it is not lit.
    #[serde(default)]
    pub emissive: bool,
}

/// A rectangular ceiling light, centred at `(x_m, y_m)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Light {
    /// Centre x, m.
    pub x_m: f64,
    /// Centre y, m.
    pub y_m: f64,
    /// Side along x, m.
    pub length_m: f64,
    /// Side along y, m.
    pub width_m: f64,
    /// Brightness: the diffuse light a surface facing it receives at 1 m, relative to full.
    pub intensity: f32,
}

/// An axis-aligned box standing on the floor or raised (a table top, a shelf, a chair seat).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxObject {
    /// Boxes with the same group (a table's top and legs) move and vanish together; empty: the
    /// box is its own group.
    #[serde(default)]
    pub group: String,
    /// Centre of the footprint `[x, y]`, m.
    pub centre_m: [f64; 2],
    /// Size `[along x, along y, height]`, m.
    pub size_m: [f64; 3],
    /// Height of its bottom above the floor, m.
    #[serde(default)]
    pub bottom_m: f64,
    /// Colour and texture.
    pub surface: Surface,
    /// Scene variations may remove it.
    #[serde(default)]
    pub optional: bool,
    /// Scene variations may move it.
    #[serde(default)]
    pub movable: bool,
}

/// A person as two upright cylinders (body and head).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Person {
    /// Position x, m.
    pub x_m: f64,
    /// Position y, m.
    pub y_m: f64,
    /// Height, m.
    pub height_m: f64,
    /// Body radius, m.
    #[serde(default = "default_person_radius")]
    pub radius_m: f64,
    /// Clothes colour.
    pub colour: Rgb,
}

fn default_person_radius() -> f64 {
    0.2
}

/// A room file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RoomError {
    /// Not valid TOML for a room.
    #[error("room file: {0}")]
    Toml(#[from] toml::de::Error),
    /// A value out of range.
    #[error("room: {what} is invalid: {why}")]
    Invalid {
        /// Which field or element.
        what: String,
        /// What is wrong with it.
        why: &'static str,
    },
}

impl Default for Room {
    fn default() -> Self {
        #[allow(clippy::expect_used)] // a constant of this crate, parsed by a unit test
        Self::from_toml(DEFAULT_ROOM_TOML).expect("the shipped default room parses")
    }
}

impl Room {
    /// Parses and validates a room file's text.
    pub fn from_toml(text: &str) -> Result<Self, RoomError> {
        let room: Room = toml::from_str(text)?;
        room.validate()?;
        Ok(room)
    }

    /// The room as TOML (for a dataset's `dataset.toml`).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Checks sizes and placements.
    pub fn validate(&self) -> Result<(), RoomError> {
        let bad = |what: String, why| Err(RoomError::Invalid { what, why });
        for (what, v) in [
            ("length_m", self.length_m),
            ("width_m", self.width_m),
            ("height_m", self.height_m),
            ("flight_area_m", self.flight_area_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(what.into(), "must be a finite number > 0");
            }
        }
        if self.flight_area_m >= self.length_m.min(self.width_m) {
            return bad("flight_area_m".into(), "must be smaller than the room");
        }
        if !(0.0..=1.0).contains(&self.ambient) {
            return bad("ambient".into(), "must be in [0, 1]");
        }
        for (i, p) in self.panels.iter().enumerate() {
            if !(p.width_m > 0.0 && p.height_m > 0.0 && p.bottom_m >= 0.0) {
                return bad(
                    format!("panels[{i}] ({})", p.name),
                    "needs width_m > 0, height_m > 0, bottom_m >= 0",
                );
            }
        }
        for (i, b) in self.boxes.iter().enumerate() {
            if !b.size_m.iter().all(|s| s.is_finite() && *s > 0.0) || b.bottom_m < 0.0 {
                return bad(
                    format!("boxes[{i}] ({})", b.group),
                    "needs sizes > 0 and bottom_m >= 0",
                );
            }
        }
        for (i, l) in self.lights.iter().enumerate() {
            if !(l.length_m > 0.0 && l.width_m > 0.0 && l.intensity >= 0.0) {
                return bad(format!("lights[{i}]"), "needs sizes > 0 and intensity >= 0");
            }
        }
        Ok(())
    }

    /// Half extents `[x, y]` of the room, m.
    pub fn half_extent_m(&self) -> [f64; 2] {
        [self.length_m / 2.0, self.width_m / 2.0]
    }

    /// The surface of a wall.
    pub fn wall(&self, id: WallId) -> &Surface {
        match id {
            WallId::North => &self.walls.north,
            WallId::South => &self.walls.south,
            WallId::East => &self.walls.east,
            WallId::West => &self.walls.west,
        }
    }

    /// The group name of box `index` (its own index when it has none).
    pub fn group_of(&self, index: usize) -> String {
        match self.boxes.get(index) {
            Some(b) if !b.group.is_empty() => b.group.clone(),
            _ => format!("box{index}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_room_parses_and_round_trips() {
        let room = Room::default();
        assert_eq!(
            (
                room.length_m,
                room.width_m,
                room.height_m,
                room.flight_area_m
            ),
            (6.0, 5.0, 3.0, 3.0)
        );
        assert!(!room.panels.is_empty() && !room.lights.is_empty() && !room.boxes.is_empty());
        let again = Room::from_toml(&room.to_toml()).expect("round trip");
        assert_eq!(again, room);
    }

    #[test]
    fn bad_rooms_are_rejected() {
        let text = DEFAULT_ROOM_TOML.replace("flight_area_m = 3.0", "flight_area_m = 9.0");
        assert!(matches!(
            Room::from_toml(&text),
            Err(RoomError::Invalid { .. })
        ));
        let text = format!("{DEFAULT_ROOM_TOML}\nbogus = 1\n");
        assert!(matches!(Room::from_toml(&text), Err(RoomError::Toml(_))));
    }
}
