//! The onboard camera of the simulated blimp: a room, a camera model and a ray-casting renderer.
//!
//! - [`Room`]: a box room (6 m x 5 m x 3 m by default) with the flight area in the middle,
//!   textured walls that each look different (so the heading is observable) and large
//!   textureless regions, a door, windows, posters, ceiling lights, furniture as boxes and people
//!   as cylinders; read from TOML ([`Room::from_toml`]), [`Room::default`] is the shipped room.
//! - [`RoomFamily`]: randomised rooms (sizes, surfaces, posters, lights, furniture) for
//!   pretraining a network that is not tied to one room; [`RoomFamily::sample`] draws one.
//! - [`SceneVariation`]: what differs between recording sessions (furniture moved or removed,
//!   people, light level and colour); [`SceneVariation::sample`] draws one from a seed.
//! - [`CameraModel`]: intrinsics (224x224, 100 deg horizontal by default), mounting offset and
//!   tilt on the gondola; [`CameraModel::project`] maps a room point to a pixel.
//! - [`Effects`]: exposure, blur, noise and the wireless-camera [`Glitch`]es of the paper's Fig. 4.
//! - [`render`] (clean) and [`render_frame`] (with effects): pure functions of their arguments,
//!   the same inputs give the same bytes.
//!
//! The renderer is single-threaded; callers parallelise over frames. One 224x224 frame costs a
//! few milliseconds on one core.
//!
//! ```
//! use sim::render::{CameraModel, Effects, Pose, Room, SceneVariation, render_frame};
//!
//! let room = Room::default();
//! let scene = SceneVariation::sample(&room, 3);
//! let camera = CameraModel::with_size(64, 48);
//! let pose = Pose::level(0.5, -0.2, 1.5, 0.3);
//! let frame = render_frame(&room, &scene, &pose, &camera, &Effects::wireless(), 42, None);
//! assert_eq!(frame.image.dimensions(), (64, 48));
//! ```

mod camera;
mod effects;
mod family;
mod raytrace;
mod room;
mod scene;

pub use camera::{CameraError, CameraFrame, CameraModel, Pose};
pub use effects::{
    Effects, Glitch, GlitchWeights, SplitMix, add_noise, apply_glitch, box_blur, draw_glitch,
};
pub use family::RoomFamily;
pub use image::RgbImage;
pub use raytrace::render_with_gain;
pub use room::{
    BoxObject, DEFAULT_ROOM_TOML, Light, Panel, Person, Rgb, Room, RoomError, Surface, Texture,
    WallId, Walls,
};
pub use scene::{Moved, SceneVariation};

/// A rendered frame and the glitch it carries, if any.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderedFrame {
    /// The image (RGB, 8 bits).
    pub image: RgbImage,
    /// The glitch applied, if any.
    pub glitch: Option<Glitch>,
}

/// Renders a clean image (nominal exposure, no effects). A pure function.
pub fn render(room: &Room, scene: &SceneVariation, pose: &Pose, camera: &CameraModel) -> RgbImage {
    render_with_gain(room, scene, pose, camera, 1.0)
}

/// Renders one camera frame with effects: a pure function of (room, scene, pose, camera,
/// effects, seed, previous pose). The seed draws the exposure jitter, the noise and the glitch.
/// A [`Glitch::Frozen`] frame shows the scene at `previous_pose` (rendered with the same seed and
/// effects but no glitch); without a previous pose the frame is not glitched.
pub fn render_frame(
    room: &Room,
    scene: &SceneVariation,
    pose: &Pose,
    camera: &CameraModel,
    effects: &Effects,
    seed: u64,
    previous_pose: Option<&Pose>,
) -> RenderedFrame {
    let mut rng = SplitMix::new(seed ^ 0xca3e_7a00_f00d_0001);
    let glitch = draw_glitch(effects, camera.width_px, camera.height_px, &mut rng);
    if glitch == Some(Glitch::Frozen) {
        return match previous_pose {
            Some(prev) => RenderedFrame {
                image: clean_with_effects(room, scene, prev, camera, effects, seed).0,
                glitch,
            },
            None => RenderedFrame {
                image: clean_with_effects(room, scene, pose, camera, effects, seed).0,
                glitch: None,
            },
        };
    }
    let (mut image, mut rng) = clean_with_effects(room, scene, pose, camera, effects, seed);
    if let Some(g) = &glitch {
        apply_glitch(&mut image, g, None, &mut rng);
    }
    RenderedFrame { image, glitch }
}

fn clean_with_effects(
    room: &Room,
    scene: &SceneVariation,
    pose: &Pose,
    camera: &CameraModel,
    effects: &Effects,
    seed: u64,
) -> (RgbImage, SplitMix) {
    let mut rng = SplitMix::new(seed ^ 0x0e1f_ec75_0000_0002);
    let jitter = (rng.unit() * 2.0 - 1.0) as f32 * effects.exposure_jitter;
    let mut image = render_with_gain(room, scene, pose, camera, effects.exposure * (1.0 + jitter));
    box_blur(&mut image, effects.blur_px);
    add_noise(&mut image, effects.noise_std, &mut rng);
    (image, rng)
}

#[cfg(test)]
mod tests {
    use std::f64::consts::PI;

    use super::*;

    fn small() -> CameraModel {
        CameraModel::with_size(64, 64)
    }

    /// A room whose walls are flat grey except one red poster, and nothing else.
    fn bare_room_with_red_square(wall: WallId, centre_m: f64, bottom_m: f64) -> Room {
        let mut room = Room::default();
        room.boxes.clear();
        room.people.clear();
        let grey = Surface {
            colour: [0.5, 0.5, 0.5],
            texture: Texture::Flat,
        };
        room.walls = Walls {
            north: grey.clone(),
            south: grey.clone(),
            east: grey.clone(),
            west: grey.clone(),
        };
        room.floor = grey.clone();
        room.ceiling = grey;
        room.panels = vec![Panel {
            name: "red".into(),
            wall,
            centre_m,
            bottom_m,
            width_m: 0.2,
            height_m: 0.2,
            surface: Surface {
                colour: [2.0, 0.0, 0.0],
                texture: Texture::Flat,
            },
            emissive: true,
        }];
        room
    }

    /// The centroid (u, v) of the red pixels.
    fn red_centroid(img: &RgbImage) -> Option<[f64; 2]> {
        let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
        for (x, y, p) in img.enumerate_pixels() {
            if p.0[0] > 200 && p.0[1] < 60 {
                su += f64::from(x) + 0.5;
                sv += f64::from(y) + 0.5;
                n += 1.0;
            }
        }
        (n > 0.0).then(|| [su / n, sv / n])
    }

    #[test]
    fn same_inputs_same_bytes() {
        let room = Room::default();
        let scene = SceneVariation::sample(&room, 11);
        let pose = Pose {
            position_ned_m: [0.4, -0.3, -1.6],
            yaw_rad: 2.0,
            roll_rad: 0.03,
            pitch_rad: -0.02,
        };
        let effects = Effects {
            glitch_rate: 0.5,
            ..Effects::wireless()
        };
        for seed in 0..6 {
            let a = render_frame(
                &room,
                &scene,
                &pose,
                &small(),
                &effects,
                seed,
                Some(&Pose::level(0.0, 0.0, 1.0, 0.0)),
            );
            let b = render_frame(
                &room,
                &scene,
                &pose,
                &small(),
                &effects,
                seed,
                Some(&Pose::level(0.0, 0.0, 1.0, 0.0)),
            );
            assert_eq!(a, b);
        }
        let c = render_frame(
            &room,
            &scene,
            &pose,
            &small(),
            &Effects::wireless(),
            1,
            None,
        );
        let d = render_frame(
            &room,
            &scene,
            &pose,
            &small(),
            &Effects::wireless(),
            2,
            None,
        );
        assert_ne!(c.image, d.image, "the seed draws the noise");
    }

    #[test]
    fn a_known_wall_point_lands_at_the_expected_pixel() {
        // GIVEN a red square centred at y = 0.8 m, 1.9 m high on the north wall (x = 3 m)
        let room = bare_room_with_red_square(WallId::North, 0.8, 1.8);
        let camera = small();
        let pose = Pose::level(0.0, 0.0, 1.5, 0.0);
        // WHEN the camera looks north from the centre at 1.5 m
        let img = render(&room, &SceneVariation::default(), &pose, &camera);
        // THEN the square appears right of centre and above it, where the pinhole model says
        let f = 32.0 / (50f64.to_radians()).tan();
        let expected = [32.0 + f * 0.8 / 3.0, 32.0 - f * 0.4 / 3.0];
        let got = red_centroid(&img).expect("the square is visible");
        assert!(
            (got[0] - expected[0]).abs() < 0.6 && (got[1] - expected[1]).abs() < 0.6,
            "{got:?} vs {expected:?}"
        );
        let projected = camera.project(&pose, [3.0, 0.8, -1.9]).expect("in front");
        assert!(
            (projected[0] - expected[0]).abs() < 1e-9 && (projected[1] - expected[1]).abs() < 1e-9
        );
    }

    #[test]
    fn heading_roll_and_pitch_move_the_image_the_expected_way() {
        let room = bare_room_with_red_square(WallId::North, 0.0, 1.4);
        let camera = small();
        let at = |yaw: f64, roll: f64, pitch: f64| {
            let pose = Pose {
                position_ned_m: [0.0, 0.0, -1.5],
                yaw_rad: yaw,
                roll_rad: roll,
                pitch_rad: pitch,
            };
            let got = red_centroid(&render(&room, &SceneVariation::default(), &pose, &camera))
                .expect("visible");
            let want = camera.project(&pose, [3.0, 0.0, -1.5]).expect("in front");
            assert!(
                (got[0] - want[0]).abs() < 0.7 && (got[1] - want[1]).abs() < 0.7,
                "{got:?} vs {want:?}"
            );
            got
        };
        let centre = at(0.0, 0.0, 0.0);
        assert!((centre[0] - 32.0).abs() < 0.5 && (centre[1] - 32.0).abs() < 0.5);
        // Turning right (yaw positive, clockwise from above) moves the scene left.
        let right = at(0.2, 0.0, 0.0);
        assert!(right[0] < centre[0] - 5.0);
        // Nose up moves the scene down.
        let up = at(0.0, 0.0, 0.1);
        assert!(up[1] > centre[1] + 2.0);
        // Rolling right (right side down) turns the scene anticlockwise: a point right of centre
        // rises. Check with the square off to the right, at yaw -0.5 (it appears right of centre).
        let level = at(-0.5, 0.0, 0.0);
        let rolled = at(-0.5, 0.15, 0.0);
        assert!(level[0] > 40.0 && rolled[1] < level[1] - 1.0);
        // A half turn shows the opposite wall: no red at all.
        let back = render(
            &room,
            &SceneVariation::default(),
            &Pose::level(0.0, 0.0, 1.5, PI),
            &camera,
        );
        assert!(red_centroid(&back).is_none());
    }

    #[test]
    fn each_wall_looks_different() {
        let room = Room::default();
        let camera = small();
        let mean = |yaw: f64| {
            let img = render(
                &room,
                &SceneVariation::default(),
                &Pose::level(0.0, 0.0, 1.5, yaw),
                &camera,
            );
            let mut m = [0.0; 3];
            for p in img.pixels() {
                for (m, v) in m.iter_mut().zip(p.0) {
                    *m += f64::from(v) / (64.0 * 64.0);
                }
            }
            m
        };
        let views: Vec<_> = [0.0, PI / 2.0, PI, -PI / 2.0]
            .iter()
            .map(|y| mean(*y))
            .collect();
        for i in 0..4 {
            for j in i + 1..4 {
                let d: f64 = (0..3).map(|c| (views[i][c] - views[j][c]).abs()).sum();
                assert!(
                    d > 6.0,
                    "views {i} and {j} look alike: {:?} {:?}",
                    views[i],
                    views[j]
                );
            }
        }
    }

    #[test]
    fn scene_variation_changes_the_image() {
        let room = Room::default();
        let pose = Pose::level(0.0, 0.0, 1.5, 0.6);
        let a = render(&room, &SceneVariation::default(), &pose, &small());
        let dim = SceneVariation {
            light_level: 0.6,
            ..SceneVariation::default()
        };
        let b = render(&room, &dim, &pose, &small());
        let sum = |i: &RgbImage| i.iter().map(|v| u64::from(*v)).sum::<u64>();
        assert!(sum(&b) < sum(&a));
        let without_table = SceneVariation {
            absent: vec!["table".into()],
            ..SceneVariation::default()
        };
        assert_ne!(render(&room, &without_table, &pose, &small()), a);
    }

    #[test]
    fn glitches_change_the_frame_and_frozen_shows_the_previous_pose() {
        let room = Room::default();
        let camera = small();
        let pose = Pose::level(0.0, 0.0, 1.5, 0.0);
        let prev = Pose::level(0.5, 0.0, 1.5, 1.0);
        let clean = render_frame(
            &room,
            &SceneVariation::default(),
            &pose,
            &camera,
            &Effects::default(),
            0,
            Some(&prev),
        )
        .image;
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..64 {
            let fx = Effects {
                glitch_rate: 1.0,
                ..Effects::default()
            };
            let f = render_frame(
                &room,
                &SceneVariation::default(),
                &pose,
                &camera,
                &fx,
                seed,
                Some(&prev),
            );
            let g = f.glitch.expect("rate 1 always glitches");
            seen.insert(g.name());
            assert_ne!(f.image, clean, "{g:?}");
            if g == Glitch::Frozen {
                assert_eq!(
                    f.image,
                    render(&room, &SceneVariation::default(), &prev, &camera)
                );
            }
        }
        assert_eq!(seen.len(), 4, "{seen:?}");
        let never = Effects {
            glitch_rate: 0.0,
            ..Effects::default()
        };
        assert!((0..32).all(|s| {
            render_frame(
                &room,
                &SceneVariation::default(),
                &pose,
                &camera,
                &never,
                s,
                None,
            )
            .glitch
            .is_none()
        }));
    }

    #[test]
    fn any_size_renders() {
        let room = Room::default();
        for (w, h) in [(1, 1), (17, 9), (100, 30)] {
            let img = render(
                &room,
                &SceneVariation::default(),
                &Pose::level(0.0, 0.0, 1.0, 0.0),
                &CameraModel::with_size(w, h),
            );
            assert_eq!(img.dimensions(), (w, h));
        }
    }
}
