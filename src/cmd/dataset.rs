//! `blimp dataset`: renders a dataset like the paper's (poses from a person walking the blimp
//! around the flight area, grouped in sessions with their own scene variations), or inspects
//! one (`--inspect DIR`: counts, coverage, and a coverage plot of train vs test).
//!
//! Defaults: 15,000 training and 1,400 test frames (the paper's 150,000 / 14,000 ratio at a tenth
//! of the size, which renders in minutes on 2 cores and trains on a CPU), 10 training and 2 test
//! sessions, 224x224 JPEG, a frame every 0.2 s of walking, the wireless camera's effects with 3%
//! glitched frames. Test sessions draw their scene variations from a separate seed stream, so no
//! test session's room (furniture, people, light) is ever seen in training.

use std::path::{Path, PathBuf};

use anyhow::Context;
use dataset::{DatasetInfo, ImageFormat, ImageInfo, PoseRow, SplitWriter};
use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sim::render::{CameraModel, Effects, Pose, Room, RoomFamily, SceneVariation, render_frame};

/// Reads and checks a room file.
pub fn read_room(path: &Path) -> anyhow::Result<Room> {
    Room::from_toml(
        &std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("room file {}", path.display()))
}

/// `blimp dataset` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct DatasetArgs {
    /// Output folder (created; existing splits are replaced).
    #[arg(long, required_unless_present = "inspect")]
    pub out: Option<PathBuf>,
    /// Training frames.
    #[arg(long, default_value_t = 15_000)]
    pub train: usize,
    /// Test frames.
    #[arg(long, default_value_t = 1_400)]
    pub test: usize,
    /// Seed of every random choice (trajectories, scene variations, camera effects).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Training sessions.
    #[arg(long, default_value_t = 10)]
    pub train_sessions: usize,
    /// Test sessions.
    #[arg(long, default_value_t = 2)]
    pub test_sessions: usize,
    /// Image width, px (default 224, or the camera file's).
    #[arg(long)]
    pub width: Option<u32>,
    /// Image height, px (default 224, or the camera file's).
    #[arg(long)]
    pub height: Option<u32>,
    /// Camera model file (TOML: width_px, height_px, hfov_deg, k1, offset_body_m, tilt_deg;
    /// every field optional); default: 224x224, 100 deg horizontal, looking straight ahead.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Image format: jpeg or png.
    #[arg(long, default_value = "jpeg")]
    pub format: ImageFormat,
    /// Room file (TOML); default: the shipped room.
    #[arg(long, conflicts_with = "random_rooms")]
    pub room: Option<PathBuf>,
    /// Shoot every session in its own randomised room instead of one room: N training rooms
    /// (one session each, replacing --train-sessions) and --test-sessions test rooms drawn
    /// from a separate stream, so no test room is a training room. Each session's room is
    /// written to DIR/rooms/session-NNNN.toml (a room file `--room` and `blimp adapt` read).
    #[arg(long, value_name = "N")]
    pub random_rooms: Option<usize>,
    /// The ranges random rooms are drawn from (TOML, every field optional: length_m, width_m,
    /// height_m, flight_area_m, ambient, panels_per_wall, furniture, people); default: rooms
    /// of 4.5-8 m x 4-7 m x 2.4-3.6 m around the 3 m flight area.
    #[arg(long, value_name = "FILE", requires = "random_rooms")]
    pub room_family: Option<PathBuf>,
    /// Fraction of frames with a wireless-camera glitch.
    #[arg(long, default_value_t = 0.03)]
    pub glitch_rate: f64,
    /// A clean camera: no noise, blur, exposure changes or glitches.
    #[arg(long)]
    pub clean: bool,
    /// Seconds of walking between frames.
    #[arg(long, default_value_t = 0.2)]
    pub frame_interval: f64,
    /// Rendering threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Inspect this dataset instead of generating one.
    #[arg(long, value_name = "DIR", conflicts_with = "out")]
    pub inspect: Option<PathBuf>,
    /// Where to write the coverage plot (default: DIR/coverage.png).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// No progress lines.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Runs `blimp dataset`.
pub fn run(args: &DatasetArgs) -> anyhow::Result<()> {
    if let Some(dir) = &args.inspect {
        let report = inspect(dir, args.plot.as_deref())?;
        println!("{report}");
        return Ok(());
    }
    let out = args.out.as_deref().context("--out is required")?;
    generate(args, out)?;
    let report = inspect(out, args.plot.as_deref())?;
    println!("{report}");
    Ok(())
}

/// A smooth random walk of the blimp carried around the flight area by a person: `n` poses
/// `interval_s` apart (integrated at 30 Hz), heights 1-2.5 m, every heading, roll and pitch of a
/// few degrees. A pure function of its arguments.
pub fn walk(seed: u64, n: usize, interval_s: f64, flight_area_m: f64) -> Vec<(f64, Pose)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let half = flight_area_m / 2.0;
    let gauss = move |rng: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
    let (mut x, mut y) = (
        rng.gen_range(-half * 0.8..half * 0.8),
        rng.gen_range(-half * 0.8..half * 0.8),
    );
    let (mut vx, mut vy) = (0.0, 0.0);
    let mut yaw: f64 = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
    let mut yaw_rate = 0.0;
    let mut h: f64 = rng.gen_range(1.1..2.4);
    let mut vh = 0.0;
    let (mut roll, mut pitch, mut roll_rate, mut pitch_rate) = (0.0f64, 0.0f64, 0.0, 0.0);
    let dt = 1.0 / 30.0;
    let steps = ((interval_s / dt).round() as usize).max(1);
    let ou =
        |v: f64, tau: f64, std: f64, g: f64| v - v / tau * dt + std * (2.0 * dt / tau).sqrt() * g;
    let mut out = Vec::with_capacity(n);
    let mut t = 0.0;
    for _ in 0..n {
        out.push((
            t,
            Pose {
                position_ned_m: [x, y, -h],
                yaw_rad: autopilot::wrap_pi(yaw),
                roll_rad: roll,
                pitch_rad: pitch,
            },
        ));
        for _ in 0..steps {
            // Walking: velocity an Ornstein-Uhlenbeck process (0.35 m/s typical), pushed back
            // near the edges of the flight area.
            vx = ou(vx, 2.0, 0.35, gauss(&mut rng))
                - 1.5 * (x.abs() - (half - 0.25)).max(0.0) * x.signum() * dt;
            vy = ou(vy, 2.0, 0.35, gauss(&mut rng))
                - 1.5 * (y.abs() - (half - 0.25)).max(0.0) * y.signum() * dt;
            x = (x + vx * dt).clamp(-half, half);
            y = (y + vy * dt).clamp(-half, half);
            // Turning: yaw rate around 0.8 rad/s typical, so every heading comes round.
            yaw_rate = ou(yaw_rate, 1.5, 0.8, gauss(&mut rng));
            yaw += yaw_rate * dt;
            // Raising and lowering: mean 1.75 m, kept within [1, 2.5] m.
            vh = ou(vh, 1.5, 0.25, gauss(&mut rng)) - 0.3 * (h - 1.75) * dt;
            h += vh * dt;
            if !(1.0..=2.5).contains(&h) {
                h = h.clamp(1.0, 2.5);
                vh = -vh * 0.5;
            }
            // Swinging in the hand: roll and pitch of about 2 degrees, at most 6.
            roll_rate = ou(roll_rate, 0.4, 0.1, gauss(&mut rng)) - 8.0 * roll * dt;
            pitch_rate = ou(pitch_rate, 0.4, 0.1, gauss(&mut rng)) - 8.0 * pitch * dt;
            roll = (roll + roll_rate * dt).clamp(-0.1, 0.1);
            pitch = (pitch + pitch_rate * dt).clamp(-0.1, 0.1);
            t += dt;
        }
    }
    out
}

fn mix(seed: u64, a: u64, b: u64) -> u64 {
    let mut z =
        seed ^ a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn table<T: serde::Serialize>(v: &T) -> anyhow::Result<toml::Table> {
    toml::Table::try_from(v).context("serialising settings for dataset.toml")
}

/// One planned split: (name, sessions with their frame counts).
fn plan(total: usize, sessions: usize, first: u32) -> Vec<(u32, usize)> {
    let k = sessions.max(1).min(total.max(1));
    (0..k)
        .map(|i| (first + i as u32, total / k + usize::from(i < total % k)))
        .filter(|(_, n)| *n > 0)
        .collect()
}

/// Renders the dataset into `out`.
pub fn generate(args: &DatasetArgs, out: &Path) -> anyhow::Result<()> {
    let room = match &args.room {
        Some(p) => read_room(p)?,
        None => Room::default(),
    };
    let family = match (&args.random_rooms, &args.room_family) {
        (None, _) => None,
        (Some(0), _) => anyhow::bail!("--random-rooms must be at least 1"),
        (Some(_), None) => Some(RoomFamily::default()),
        (Some(_), Some(p)) => {
            let f: RoomFamily = toml::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("room family file {}", p.display()))?;
            f.validate()
                .with_context(|| format!("room family file {}", p.display()))?;
            Some(f)
        }
    };
    // The room of each session: the one room, or a random room of the family per session
    // (training and test rooms from separate seed streams).
    let room_of = |stream: u64, session: u32| match &family {
        None => room.clone(),
        Some(f) => f.sample(mix(args.seed, 20 + stream, u64::from(session))),
    };
    let mut camera = match &args.camera {
        Some(p) => toml::from_str::<CameraModel>(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("camera file {}", p.display()))?,
        None => CameraModel::default(),
    };
    camera.width_px = args.width.unwrap_or(camera.width_px);
    camera.height_px = args.height.unwrap_or(camera.height_px);
    camera.validate()?;
    anyhow::ensure!(
        args.frame_interval > 0.0 && args.frame_interval.is_finite(),
        "--frame-interval must be > 0"
    );
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.glitch_rate),
        "--glitch-rate must be in [0, 1]"
    );
    let effects = if args.clean {
        Effects::default()
    } else {
        Effects {
            glitch_rate: args.glitch_rate,
            ..Effects::wireless()
        }
    };
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()))
        .max(1);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let image = ImageInfo {
        width_px: camera.width_px,
        height_px: camera.height_px,
        format: args.format,
    };
    let mut info = DatasetInfo::new(image, "rendered");
    info.camera = table(&camera)?;
    info.room = match &family {
        None => table(&room)?,
        Some(f) => {
            let mut t = toml::Table::new();
            t.insert(
                "name".into(),
                format!("random rooms ({} training)", args.random_rooms.unwrap_or(0)).into(),
            );
            t.insert("flight_area_m".into(), toml::Value::Float(f.flight_area_m));
            t.insert("family".into(), toml::Value::Table(table(f)?));
            t.insert(
                "rooms".into(),
                "rooms/session-NNNN.toml, one per session".into(),
            );
            t
        }
    };
    if family.is_some() {
        std::fs::create_dir_all(out.join("rooms"))
            .with_context(|| format!("creating {}", out.join("rooms").display()))?;
    }
    let mut generator = toml::Table::new();
    generator.insert("seed".into(), toml::Value::Integer(args.seed as i64));
    generator.insert(
        "frame_interval_s".into(),
        toml::Value::Float(args.frame_interval),
    );
    generator.insert(
        "trajectory".into(),
        toml::Value::String(
            "a person walking the blimp around the flight area (blimp::cmd::dataset::walk)".into(),
        ),
    );
    generator.insert("effects".into(), toml::Value::Table(table(&effects)?));
    let mut variations = toml::Table::new();
    let train_sessions = args.random_rooms.unwrap_or(args.train_sessions);
    let train_plan = plan(args.train, train_sessions, 0);
    let first_test = train_plan.len() as u32;
    let test_plan = plan(args.test, args.test_sessions, first_test);
    let mut train_scenes = Vec::new();
    for (split, plan, stream) in [("train", &train_plan, 1u64), ("test", &test_plan, 2u64)] {
        let mut writer = SplitWriter::create(out, split, &image)?;
        let total: usize = plan.iter().map(|(_, n)| n).sum();
        let mut done = 0usize;
        let mut next_report = 0.1;
        for &(session, n) in plan {
            let room = room_of(stream, session);
            if family.is_some() {
                let path = out.join("rooms").join(format!("session-{session:04}.toml"));
                std::fs::write(&path, room.to_toml())
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            let room = &room;
            let mut scene =
                SceneVariation::sample(room, mix(args.seed, stream, u64::from(session)));
            let mut salt = 0;
            while stream == 2 && train_scenes.contains(&scene) {
                salt += 1;
                scene = SceneVariation::sample(
                    room,
                    mix(args.seed, stream + 100 * salt, u64::from(session)),
                );
            }
            if stream == 1 {
                train_scenes.push(scene.clone());
            }
            variations.insert(session.to_string(), toml::Value::Table(table(&scene)?));
            let poses = walk(
                mix(args.seed, 10 + stream, u64::from(session)),
                n,
                args.frame_interval,
                room.flight_area_m,
            );
            for block in (0..n).collect::<Vec<_>>().chunks(threads * 16) {
                let encoded = render_block(
                    block, &poses, room, &scene, &camera, &effects, args, session, stream, threads,
                )?;
                for (i, bytes) in block.iter().zip(encoded) {
                    let (t, pose) = poses[*i];
                    let sample = PoseRow {
                        file: writer.next_file_name(),
                        timestamp_s: t,
                        position_ned_m: pose.position_ned_m,
                        yaw_rad: pose.yaw_rad,
                        roll_rad: pose.roll_rad,
                        pitch_rad: pose.pitch_rad,
                        session,
                    };
                    writer.write_encoded(sample, &bytes)?;
                }
                done += block.len();
                if !args.quiet && done as f64 >= next_report * total as f64 {
                    eprintln!("{split}: {done}/{total} frames");
                    next_report += 0.1;
                }
            }
        }
        info.splits.insert(split.into(), writer.finish()?);
    }
    generator.insert("sessions".into(), toml::Value::Table(variations));
    info.generator = generator;
    dataset::write_info(out, &info)?;
    Ok(())
}

#[allow(clippy::too_many_arguments)] // one block of the render job: its poses, the scene, the camera and the output
fn render_block(
    block: &[usize],
    poses: &[(f64, Pose)],
    room: &Room,
    scene: &SceneVariation,
    camera: &CameraModel,
    effects: &Effects,
    args: &DatasetArgs,
    session: u32,
    stream: u64,
    threads: usize,
) -> anyhow::Result<Vec<Vec<u8>>> {
    let per = block.len().div_ceil(threads).max(1);
    let results: Vec<anyhow::Result<Vec<Vec<u8>>>> = std::thread::scope(|s| {
        let handles: Vec<_> = block
            .chunks(per)
            .map(|chunk| {
                s.spawn(move || {
                    chunk
                        .iter()
                        .map(|&i| {
                            let prev = i.checked_sub(1).map(|p| &poses[p].1);
                            let seed = mix(
                                args.seed,
                                1000 + stream,
                                (u64::from(session) << 32) | i as u64,
                            );
                            let frame =
                                render_frame(room, scene, &poses[i].1, camera, effects, seed, prev);
                            dataset::encode(&frame.image, args.format).context("encoding a frame")
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a rendering thread panicked")))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(block.len());
    for r in results {
        out.extend(r?);
    }
    Ok(out)
}

/// Loads and checks a dataset, writes its coverage plot, and returns the report text.
pub fn inspect(dir: &Path, plot_path: Option<&Path>) -> anyhow::Result<String> {
    let ds = dataset::load(dir)?;
    let area = ds
        .info
        .room
        .get("flight_area_m")
        .and_then(|v| v.as_float())
        .unwrap_or(3.0);
    let mut report = format!(
        "dataset {} ({}, {}x{} {:?}, flight area {area} m x {area} m)\n",
        dir.display(),
        ds.info.source,
        ds.info.image.width_px,
        ds.info.image.height_px,
        ds.info.image.format
    );
    for (name, split) in &ds.splits {
        report.push_str(&format!(
            "  {name}: {}\n",
            dataset::coverage(&split.samples, area, 0.25)
        ));
    }
    let plot = plot_path.map_or_else(|| dir.join("coverage.png"), Path::to_path_buf);
    coverage_plot(&plot, &ds, area)?;
    report.push_str(&format!("coverage plot: {}", plot.display()));
    Ok(report)
}

/// Positions (top-down, x north up) and heading histograms of every split.
fn coverage_plot(path: &Path, ds: &dataset::Dataset, area: f64) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (1400, 700)).into_drawing_area();
    root.fill(&WHITE).context("plot background")?;
    let (left, right) = root.split_horizontally(700);
    // Train blue, test red, any other split green or magenta.
    let colour_of = |k: usize, name: &str| match name {
        "train" => BLUE,
        "test" => RED,
        _ => [GREEN, MAGENTA][k % 2],
    };
    let h = area / 2.0 + 0.25;
    let mut chart = ChartBuilder::on(&left)
        .caption(
            "Positions (top-down: x north up, y east right)",
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(-h..h, -h..h)
        .context("plot axes")?;
    chart
        .configure_mesh()
        .x_desc("y east (m)")
        .y_desc("x north (m)")
        .draw()
        .context("plot mesh")?;
    for (k, (name, split)) in ds.splits.iter().enumerate() {
        let c = colour_of(k, name);
        let step = (split.samples.len() / 4000).max(1);
        chart
            .draw_series(split.samples.iter().step_by(step).map(|s| {
                Circle::new(
                    (s.position_ned_m[1], s.position_ned_m[0]),
                    2,
                    c.mix(0.5).filled(),
                )
            }))
            .context("plot positions")?
            .label(format!("{name} ({})", split.samples.len()))
            .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
    }
    let square = [
        (-area / 2.0, -area / 2.0),
        (-area / 2.0, area / 2.0),
        (area / 2.0, area / 2.0),
        (area / 2.0, -area / 2.0),
        (-area / 2.0, -area / 2.0),
    ];
    chart
        .draw_series(std::iter::once(PathElement::new(
            square.to_vec(),
            BLACK.stroke_width(2),
        )))
        .context("plot flight area")?;
    runtime::plot::draw_legend(&mut chart)?;
    let fractions: Vec<(String, Vec<(f64, f64)>)> = ds
        .splits
        .iter()
        .map(|(name, split)| {
            let cov = dataset::coverage(&split.samples, area, 0.25);
            let n = cov.count.max(1) as f64;
            (
                name.clone(),
                cov.heading_histogram
                    .iter()
                    .enumerate()
                    .map(|(i, v)| (-175.0 + 10.0 * i as f64, *v as f64 / n))
                    .collect(),
            )
        })
        .collect();
    let top = fractions
        .iter()
        .flat_map(|(_, f)| f.iter().map(|p| p.1))
        .fold(0.05, f64::max)
        * 1.1;
    let mut hist = ChartBuilder::on(&right)
        .caption(
            "Headings (fraction of frames per 10 deg)",
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-180.0..180.0, 0.0..top)
        .context("plot axes")?;
    hist.configure_mesh()
        .x_desc("heading (deg, 0 = north, 90 = east)")
        .y_desc("fraction")
        .draw()
        .context("plot mesh")?;
    for (k, (name, pts)) in fractions.into_iter().enumerate() {
        let c = colour_of(k, &name);
        hist.draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .context("plot headings")?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    runtime::plot::draw_legend(&mut hist)?;
    runtime::plot::present(&root, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walks_stay_in_the_area_are_smooth_and_turn_all_the_way_round() {
        let poses = walk(3, 3000, 0.2, 3.0);
        assert_eq!(poses, walk(3, 3000, 0.2, 3.0));
        let mut bins = [false; 36];
        for w in poses.windows(2) {
            let (a, b) = (w[0].1, w[1].1);
            let step = ((a.position_ned_m[0] - b.position_ned_m[0]).powi(2)
                + (a.position_ned_m[1] - b.position_ned_m[1]).powi(2))
            .sqrt();
            assert!(
                step < 0.5,
                "a smooth walk moves < 0.5 m in 0.2 s, moved {step}"
            );
        }
        for (_, p) in &poses {
            assert!(p.position_ned_m[0].abs() <= 1.5 && p.position_ned_m[1].abs() <= 1.5);
            assert!((1.0..=2.5).contains(&-p.position_ned_m[2]));
            assert!(p.roll_rad.abs() <= 0.1 && p.pitch_rad.abs() <= 0.1);
            bins[(((p.yaw_rad.to_degrees() + 180.0) / 10.0) as usize).min(35)] = true;
        }
        assert!(bins.iter().all(|b| *b), "every heading");
        let cov = dataset::coverage(
            &poses
                .iter()
                .map(|(t, p)| PoseRow {
                    file: String::new(),
                    timestamp_s: *t,
                    position_ned_m: p.position_ned_m,
                    yaw_rad: p.yaw_rad,
                    roll_rad: p.roll_rad,
                    pitch_rad: p.pitch_rad,
                    session: 0,
                })
                .collect::<Vec<_>>(),
            3.0,
            0.25,
        );
        assert!(
            cov.cells_covered as f64 >= 0.8 * cov.cells_total as f64,
            "{cov}"
        );
    }

    #[test]
    fn plans_split_frames_over_sessions() {
        assert_eq!(plan(10, 3, 0), vec![(0, 4), (1, 3), (2, 3)]);
        assert_eq!(plan(2, 5, 7), vec![(7, 1), (8, 1)]);
        assert_eq!(plan(0, 2, 0), Vec::<(u32, usize)>::new());
    }
}
