//! Synthetic views (`vision::ViewAugment`) against the renderer: turning a rendered frame must
//! give the frame the renderer draws at the turned label, for the cameras datasets are shot
//! with (pinhole or distorted, level or tilted, at the body origin or offset from it).

use sim::render::{CameraModel, Pose, Room, SceneVariation, render};
use vision::{Pose2, ViewAugment};

/// Mean absolute difference per channel, over the pixels at least `margin` px from the
/// border (the strip a turn cannot see is filled from the edge).
fn mean_abs_diff(a: &image::RgbImage, b: &image::RgbImage, margin: u32) -> f64 {
    let (w, h) = a.dimensions();
    let mut sum = 0.0;
    let mut n = 0usize;
    for y in margin..h - margin {
        for x in margin..w - margin {
            for c in 0..3 {
                sum +=
                    (f64::from(a.get_pixel(x, y).0[c]) - f64::from(b.get_pixel(x, y).0[c])).abs();
                n += 1;
            }
        }
    }
    sum / n as f64
}

fn check(camera: CameraModel, yaw_deg: f64, roll_deg: f64, pitch_deg: f64) {
    let room = Room::default();
    let scene = SceneVariation::default();
    let pose = Pose::level(0.4, -0.3, 1.6, 0.7);
    let view = ViewAugment {
        camera: blimp::cmd::train::lens(&camera),
        ..ViewAugment::default()
    };
    let mut img = render(&room, &scene, &pose, &camera);
    let mut label = Pose2 {
        x_m: pose.position_ned_m[0] as f32,
        y_m: pose.position_ned_m[1] as f32,
        yaw_rad: pose.yaw_rad as f32,
    };
    let before = img.clone();
    view.turn(
        &mut img,
        &mut label,
        yaw_deg.to_radians(),
        roll_deg.to_radians(),
        pitch_deg.to_radians(),
    );
    // The heading moved by the turn; roll and pitch are the body's, about its own axes when
    // the camera is level.
    let mut truth = Pose {
        position_ned_m: [
            f64::from(label.x_m),
            f64::from(label.y_m),
            pose.position_ned_m[2],
        ],
        yaw_rad: f64::from(label.yaw_rad),
        ..pose
    };
    if camera.tilt_deg == 0.0 {
        truth.roll_rad = roll_deg.to_radians();
        truth.pitch_rad = pitch_deg.to_radians();
    }
    assert!(
        (f64::from(label.yaw_rad) - (pose.yaw_rad + yaw_deg.to_radians())).abs() < 1e-6,
        "heading {} after a turn of {yaw_deg} deg from {}",
        label.yaw_rad,
        pose.yaw_rad
    );
    // The turned frame is nearest the render at its label: nearer than the renders half a
    // degree either side of its heading or one degree either side of its roll and pitch. (It
    // is not equal to it: resampling blurs the textures a little, about as much as a fifth of a
    // degree of turn changes the render.)
    let margin = camera.width_px / 6;
    let at = |p: &Pose| mean_abs_diff(&img, &render(&room, &scene, p, &camera), margin);
    let here = at(&truth);
    let half = 0.5f64.to_radians();
    let one = 1f64.to_radians();
    let mut others = vec![
        (
            "heading -0.5 deg",
            Pose {
                yaw_rad: truth.yaw_rad - half,
                ..truth
            },
        ),
        (
            "heading +0.5 deg",
            Pose {
                yaw_rad: truth.yaw_rad + half,
                ..truth
            },
        ),
    ];
    if camera.tilt_deg == 0.0 {
        for (what, d_roll, d_pitch) in [
            ("roll -1 deg", -one, 0.0),
            ("roll +1 deg", one, 0.0),
            ("pitch -1 deg", 0.0, -one),
            ("pitch +1 deg", 0.0, one),
        ] {
            let p = Pose {
                roll_rad: truth.roll_rad + d_roll,
                pitch_rad: truth.pitch_rad + d_pitch,
                ..truth
            };
            others.push((what, p));
        }
    }
    let unturned = mean_abs_diff(&before, &render(&room, &scene, &truth, &camera), margin);
    assert!(
        here < 8.0 && here < 0.5 * unturned,
        "{camera:?} turned by ({yaw_deg}, {roll_deg}, {pitch_deg}) deg: {here:.2} from the render at the label, unturned {unturned:.2}"
    );
    for (what, p) in others {
        let there = at(&p);
        assert!(
            here < there,
            "{camera:?} turned by ({yaw_deg}, {roll_deg}, {pitch_deg}) deg: {here:.2} from the render at the label, {there:.2} from the one at {what}"
        );
    }
}

fn camera() -> CameraModel {
    CameraModel {
        width_px: 128,
        height_px: 128,
        ..CameraModel::default()
    }
}

#[test]
fn a_turned_frame_is_the_frame_rendered_at_the_turned_heading() {
    for yaw in [-10.0, -4.0, 6.0, 10.0] {
        check(camera(), yaw, 0.0, 0.0);
    }
}

#[test]
fn rolled_and_pitched_frames_match_the_renderer_too() {
    check(camera(), 0.0, 3.0, 0.0);
    check(camera(), 0.0, 0.0, -3.0);
    check(camera(), 5.0, -2.0, 2.0);
}

#[test]
fn distorted_tilted_and_offset_cameras_turn_about_their_own_centre() {
    check(
        CameraModel {
            k1: 0.2,
            ..camera()
        },
        8.0,
        0.0,
        0.0,
    );
    check(
        CameraModel {
            tilt_deg: 12.0,
            ..camera()
        },
        -7.0,
        0.0,
        0.0,
    );
    // 0.3 m ahead of and 0.1 m right of the body origin: the body swings round the camera.
    check(
        CameraModel {
            offset_body_m: [0.3, 0.1, 0.15],
            ..camera()
        },
        9.0,
        0.0,
        0.0,
    );
}
