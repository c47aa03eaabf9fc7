//! `blimp mission show FILE` and `blimp mission convert IN OUT`: QGroundControl .plan and
//! QGC WPL 110 files for people without a ground station.

use std::path::{Path, PathBuf};

use anyhow::Context;
use missions::plan::PlanFile;
use missions::{
    Command, GeoOrigin, MissionType, Position, decode_fence, decode_mission, decode_rally,
};

/// `blimp mission` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct MissionArgs {
    #[command(subcommand)]
    command: MissionCommand,
}

#[derive(Clone, Debug, clap::Subcommand)]
enum MissionCommand {
    /// Print a plan file's mission, fence and rally points in words and room coordinates.
    Show {
        /// A .plan (JSON) or QGC WPL 110 file.
        file: PathBuf,
    },
    /// Convert between .plan and WPL; the output format follows the output file's extension
    /// (`.plan` for QGroundControl JSON, anything else for WPL 110).
    Convert {
        /// Input file (.plan or WPL).
        input: PathBuf,
        /// Output file.
        output: PathBuf,
    },
}

/// Reads and validates a plan file (either format).
pub fn load(path: &Path) -> anyhow::Result<PlanFile> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let plan = PlanFile::parse(&text).with_context(|| format!("parsing {}", path.display()))?;
    plan.validate().map_err(|(t, seq, e)| {
        anyhow::anyhow!("{}: {t:?} item {seq} rejected: {e:?}", path.display())
    })?;
    Ok(plan)
}

/// Runs `blimp mission ...`.
pub fn run(args: &MissionArgs, origin: &GeoOrigin) -> anyhow::Result<()> {
    match &args.command {
        MissionCommand::Show { file } => {
            let plan = load(file)?;
            print!("{}", describe(&plan, origin)?);
            Ok(())
        }
        MissionCommand::Convert { input, output } => {
            let plan = load(input)?;
            let text = if output.extension().is_some_and(|e| e == "plan") {
                plan.to_qgc_json().context("writing .plan")?
            } else {
                plan.to_wpl()
            };
            std::fs::write(output, text)
                .with_context(|| format!("writing {}", output.display()))?;
            println!(
                "{} -> {}: {} mission items, {} fence items, {} rally points",
                input.display(),
                output.display(),
                plan.mission.len(),
                plan.fence.len(),
                plan.rally.len()
            );
            Ok(())
        }
    }
}

fn at(p: &Position, origin: &GeoOrigin) -> String {
    let [n, e, d] = p.resolve(origin, [0.0; 3]);
    match p {
        Position::Current { .. } => format!("here, height {:.2} m", -d),
        _ => format!("({n:+.2}, {e:+.2}) m, height {:.2} m", -d),
    }
}

/// A plan in words.
pub fn describe(plan: &PlanFile, origin: &GeoOrigin) -> anyhow::Result<String> {
    use std::fmt::Write as _;
    let mut s = String::new();
    let items = decode_mission(&plan.mission)
        .map_err(|(seq, e)| anyhow::anyhow!("mission item {seq}: {e:?}"))?;
    let _ = writeln!(
        s,
        "mission: {} items (room frame: x north, y east)",
        items.len()
    );
    for it in &items {
        let what = match &it.command {
            Command::Waypoint {
                position,
                hold_s,
                acceptance_radius_m,
                ..
            } => format!(
                "waypoint {}{}{}",
                at(position, origin),
                if *hold_s > 0.0 {
                    format!(", hold {hold_s:.1} s")
                } else {
                    String::new()
                },
                acceptance_radius_m.map_or(String::new(), |r| format!(", within {r:.2} m"))
            ),
            Command::Takeoff { position } => format!("take off to {}", at(position, origin)),
            Command::Land { position } => format!("land at {}", at(position, origin)),
            Command::LoiterTime { position, time_s } => {
                format!("loiter {time_s:.1} s at {}", at(position, origin))
            }
            Command::LoiterUnlimited { position } => {
                format!("loiter at {} until told", at(position, origin))
            }
            Command::ReturnToLaunch => "return to launch".into(),
            Command::DoJump { target_seq, repeat } => {
                format!("jump to item {target_seq}, {repeat} time(s)")
            }
            Command::ChangeSpeed { speed_mps } => format!("cruise at {speed_mps:.2} m/s"),
            Command::ConditionYaw {
                angle_rad,
                relative,
                ..
            } => {
                format!(
                    "turn {} {:.1} deg",
                    if *relative { "by" } else { "to" },
                    angle_rad.to_degrees()
                )
            }
            Command::Delay { time_s } => format!("wait {time_s:.1} s"),
            Command::RegionOfInterest { position: Some(p) } => {
                format!("face {}", at(p, origin))
            }
            Command::RegionOfInterest { position: None } => "clear the region of interest".into(),
        };
        let _ = writeln!(s, "  {:3}  {what}", it.seq);
    }
    let fence =
        decode_fence(&plan.fence).map_err(|(seq, e)| anyhow::anyhow!("fence item {seq}: {e:?}"))?;
    let _ = writeln!(
        s,
        "fence: {} polygon(s), {} circle(s)",
        fence.polygons.len(),
        fence.circles.len()
    );
    let rally = decode_rally(&plan.rally)
        .map_err(|(seq, e)| anyhow::anyhow!("rally point {seq}: {e:?}"))?;
    let _ = writeln!(s, "rally points: {}", rally.len());
    for r in &rally {
        let _ = writeln!(s, "  {}", at(r, origin));
    }
    let _ = MissionType::Mission;
    Ok(s)
}
