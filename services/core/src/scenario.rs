//! Scenario files (`scenarios/*.toml`): parsing, validation, and conversion to the wire
//! [`Scenario`](crate::msg::Scenario) that the simulator receives. This is the only parser of the
//! format; the simulator gets the validated protobuf. The format is documented in scenarios/README.md.
//!
//! A malformed file is refused with the file, the line and the field in the message.

use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use crate::{Controller, msg};

/// Limits that a scenario's values must respect (also the limits of `--vx/--vy/--wz`).
pub mod limits {
    pub const MAX_DURATION_S: f64 = 3600.0;
    pub const MAX_ABS_VX_M_S: f64 = 1.0;
    pub const MAX_ABS_VY_M_S: f64 = 0.5;
    pub const MAX_ABS_WZ_RAD_S: f64 = 1.5;
    /// |vx|, |vy|, |wz| limits in that order.
    pub const VELOCITY: [f64; 3] = [MAX_ABS_VX_M_S, MAX_ABS_VY_M_S, MAX_ABS_WZ_RAD_S];
    pub const MAX_PUSH_FORCE_N: f64 = 1000.0;
    pub const MAX_PUSH_DURATION_S: f64 = 5.0;
    pub const PUSH_HEIGHT_RANGE_M: [f64; 2] = [-0.4, 0.55];
    pub const WALL_DISTANCE_RANGE_M: [f64; 2] = [0.15, 10.0];
    pub const MAX_ABS_WALL_YAW_DEG: f64 = 45.0;
    pub const MAX_ABS_WALL_TILT_DEG: f64 = 30.0;
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileScenario {
    name: Option<String>,
    duration: Option<Spanned<f64>>,
    controller: Option<Spanned<String>>,
    seed: Option<Spanned<i64>>,
    #[serde(default)]
    walls: Vec<FileWall>,
    #[serde(default)]
    commands: Vec<FileCommand>,
    #[serde(default)]
    pushes: Vec<FilePush>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileWall {
    side: Spanned<String>,
    distance: Option<Spanned<f64>>,
    #[serde(default)]
    yaw_deg: Option<Spanned<f64>>,
    #[serde(default)]
    tilt_deg: Option<Spanned<f64>>,
    length: Option<Spanned<f64>>,
    height: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileCommand {
    t: Spanned<f64>,
    #[serde(default)]
    vx: Option<Spanned<f64>>,
    #[serde(default)]
    vy: Option<Spanned<f64>>,
    #[serde(default)]
    wz: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FilePush {
    t: Spanned<f64>,
    force: Spanned<Vec<f64>>,
    #[serde(default)]
    height: Option<Spanned<f64>>,
    duration: Spanned<f64>,
}

/// Defaults of fields a scenario may leave out.
pub const DEFAULT_DURATION_S: f64 = 10.0;
pub const DEFAULT_CONTROLLER: Controller = Controller::Stand;
pub const DEFAULT_WALL_DISTANCE_M: f64 = 0.5;
pub const DEFAULT_WALL_LENGTH_M: f64 = 20.0;
pub const DEFAULT_WALL_HEIGHT_M: f64 = 1.2;

#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct ScenarioError {
    pub file: String,
    pub message: String,
}

struct Ctx<'a> {
    file: &'a str,
    text: &'a str,
}

impl Ctx<'_> {
    fn line_of(&self, span: &Range<usize>) -> usize {
        self.text[..span.start.min(self.text.len())].matches('\n').count() + 1
    }
    fn err(&self, span: &Range<usize>, field: &str, message: impl std::fmt::Display) -> ScenarioError {
        ScenarioError {
            file: self.file.to_string(),
            message: format!("line {}: field `{field}`: {message}", self.line_of(span)),
        }
    }
    fn range(&self, v: &Spanned<f64>, field: &str, lo: f64, hi: f64) -> Result<f64, ScenarioError> {
        let x = *v.get_ref();
        if !x.is_finite() || x < lo || x > hi {
            return Err(self.err(&v.span(), field, format!("{x} is outside [{lo}, {hi}]")));
        }
        Ok(x)
    }
    fn opt(&self, v: &Option<Spanned<f64>>, field: &str, lo: f64, hi: f64, default: f64) -> Result<f64, ScenarioError> {
        v.as_ref().map_or(Ok(default), |v| self.range(v, field, lo, hi))
    }
}

/// The scenario's controller. A parsed scenario names a known one; a scenario built elsewhere (a
/// message off the bus) may not.
pub fn controller(s: &msg::Scenario) -> Result<Controller, crate::controller::UnknownController> {
    s.controller.parse()
}

/// Parses and validates scenario text. `file` names it in errors; `default_name` is used when the
/// file has no `name` (the file stem).
pub fn parse(text: &str, file: &str, default_name: &str) -> Result<msg::Scenario, ScenarioError> {
    let raw: FileScenario = toml::from_str(text)
        .map_err(|e| ScenarioError { file: file.to_string(), message: toml_error_message(text, &e) })?;
    let ctx = Ctx { file, text };
    let duration = ctx.opt(&raw.duration, "duration", 1e-3, limits::MAX_DURATION_S, DEFAULT_DURATION_S)?;
    let controller = match &raw.controller {
        Some(c) if c.get_ref().trim().is_empty() => {
            return Err(ctx.err(&c.span(), "controller", "is empty"));
        }
        Some(c) => match c.get_ref().parse::<Controller>() {
            Ok(known) => known.name().to_string(),
            Err(e) => return Err(ctx.err(&c.span(), "controller", e)),
        },
        None => DEFAULT_CONTROLLER.name().to_string(),
    };
    let seed = match &raw.seed {
        Some(s) if *s.get_ref() < 0 => return Err(ctx.err(&s.span(), "seed", "must be >= 0")),
        Some(s) => *s.get_ref() as u64,
        None => 1,
    };
    let mut walls = Vec::new();
    for (i, w) in raw.walls.iter().enumerate() {
        let f = |name: &str| format!("walls[{i}].{name}");
        let side = match w.side.get_ref().as_str() {
            "left" => msg::WallSide::Left,
            "right" => msg::WallSide::Right,
            other => {
                return Err(ctx.err(&w.side.span(), &f("side"), format!("{other:?} is not left or right")));
            }
        };
        let [dlo, dhi] = limits::WALL_DISTANCE_RANGE_M;
        walls.push(msg::Wall {
            side: side as i32,
            distance_m: ctx.opt(&w.distance, &f("distance"), dlo, dhi, DEFAULT_WALL_DISTANCE_M)?,
            yaw_deg: ctx.opt(
                &w.yaw_deg,
                &f("yaw_deg"),
                -limits::MAX_ABS_WALL_YAW_DEG,
                limits::MAX_ABS_WALL_YAW_DEG,
                0.0,
            )?,
            tilt_deg: ctx.opt(
                &w.tilt_deg,
                &f("tilt_deg"),
                -limits::MAX_ABS_WALL_TILT_DEG,
                limits::MAX_ABS_WALL_TILT_DEG,
                0.0,
            )?,
            length_m: ctx.opt(&w.length, &f("length"), 0.1, 1000.0, DEFAULT_WALL_LENGTH_M)?,
            height_m: ctx.opt(&w.height, &f("height"), 0.1, 10.0, DEFAULT_WALL_HEIGHT_M)?,
        });
    }
    let mut commands = Vec::new();
    let mut last_t = f64::NEG_INFINITY;
    for (i, c) in raw.commands.iter().enumerate() {
        let f = |name: &str| format!("commands[{i}].{name}");
        let t = ctx.range(&c.t, &f("t"), 0.0, limits::MAX_DURATION_S)?;
        if t < last_t {
            return Err(ctx.err(&c.t.span(), &f("t"), format!("{t} is earlier than the previous command ({last_t})")));
        }
        last_t = t;
        commands.push(msg::ScheduledVelocity {
            t_s: t,
            command: Some(msg::VelocityCommand {
                vx_m_s: ctx.opt(&c.vx, &f("vx"), -limits::MAX_ABS_VX_M_S, limits::MAX_ABS_VX_M_S, 0.0)?,
                vy_m_s: ctx.opt(&c.vy, &f("vy"), -limits::MAX_ABS_VY_M_S, limits::MAX_ABS_VY_M_S, 0.0)?,
                wz_rad_s: ctx.opt(&c.wz, &f("wz"), -limits::MAX_ABS_WZ_RAD_S, limits::MAX_ABS_WZ_RAD_S, 0.0)?,
            }),
        });
    }
    let mut pushes = Vec::new();
    for (i, p) in raw.pushes.iter().enumerate() {
        let f = |name: &str| format!("pushes[{i}].{name}");
        let t = ctx.range(&p.t, &f("t"), 0.0, limits::MAX_DURATION_S)?;
        let force = p.force.get_ref();
        if force.len() != 3 {
            return Err(ctx.err(
                &p.force.span(),
                &f("force"),
                format!("needs 3 numbers [fx, fy, fz], got {}", force.len()),
            ));
        }
        let norm = (force[0] * force[0] + force[1] * force[1] + force[2] * force[2]).sqrt();
        if !norm.is_finite() || norm > limits::MAX_PUSH_FORCE_N {
            return Err(ctx.err(
                &p.force.span(),
                &f("force"),
                format!("|F| = {norm} N exceeds {} N", limits::MAX_PUSH_FORCE_N),
            ));
        }
        let [hlo, hhi] = limits::PUSH_HEIGHT_RANGE_M;
        pushes.push(msg::ScheduledPush {
            t_s: t,
            push: Some(msg::PushCommand {
                id: format!("scenario-{i}"),
                force_world_n: Some(msg::Vec3::from_array([force[0], force[1], force[2]])),
                height_above_com_m: ctx.opt(&p.height, &f("height"), hlo, hhi, 0.0)?,
                duration_s: ctx.range(&p.duration, &f("duration"), 1e-3, limits::MAX_PUSH_DURATION_S)?,
            }),
        });
    }
    Ok(msg::Scenario {
        name: raw.name.unwrap_or_else(|| default_name.to_string()),
        duration_s: duration,
        controller,
        seed,
        walls,
        commands,
        pushes,
    })
}

fn toml_error_message(text: &str, e: &toml::de::Error) -> String {
    let line = e.span().map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
    let msg = e.message().trim();
    match line {
        Some(l) => format!("line {l}: {msg}"),
        None => msg.to_string(),
    }
}

/// Where scenario names are looked up: `<root>/scenarios`.
pub fn scenarios_dir(root: &Path) -> PathBuf {
    root.join("scenarios")
}

/// Names (file stems) of the shipped scenarios, sorted.
pub fn known_names(root: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(scenarios_dir(root))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let p = e.path();
            if p.extension()? != "toml" {
                return None;
            }
            Some(p.file_stem()?.to_string_lossy().into_owned())
        })
        .collect();
    names.sort();
    names
}

/// Loads a scenario by name (a file stem in scenarios/) or by path (anything with a `/` or ending
/// in `.toml`). An unknown name lists the known ones.
pub fn load(root: &Path, name_or_path: &str) -> Result<(msg::Scenario, PathBuf), ScenarioError> {
    let path = if name_or_path.contains('/') || name_or_path.ends_with(".toml") {
        PathBuf::from(name_or_path)
    } else {
        let p = scenarios_dir(root).join(format!("{name_or_path}.toml"));
        if !p.is_file() {
            return Err(ScenarioError {
                file: name_or_path.to_string(),
                message: format!("unknown scenario; known scenarios: {}", known_names(root).join(", ")),
            });
        }
        p
    };
    let file = path.display().to_string();
    let text = std::fs::read_to_string(&path)
        .map_err(|e| ScenarioError { file: file.clone(), message: format!("cannot read: {e}") })?;
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    Ok((parse(&text, &file, &stem)?, path))
}

/// The velocity command [vx, vy, wz] in force at `t_s`: the last schedule entry with t_s <= t
/// (zero before any).
pub fn command_at(schedule: &[msg::ScheduledVelocity], t_s: f64) -> [f64; 3] {
    let mut c = [0.0; 3];
    for s in schedule {
        if s.t_s <= t_s + 1e-12 {
            let v = s.command.unwrap_or_default();
            c = [v.vx_m_s, v.vy_m_s, v.wz_rad_s];
        }
    }
    c
}

/// The first component of [vx, vy, wz] that is not finite or beyond [`limits::VELOCITY`]:
/// (index, value, limit).
pub fn velocity_out_of_limits(v: [f64; 3]) -> Option<(usize, f64, f64)> {
    (0..3).find(|&i| !(v[i].is_finite() && v[i].abs() <= limits::VELOCITY[i])).map(|i| (i, v[i], limits::VELOCITY[i]))
}

/// The scenario's mirror image about the world's x–z plane (y → −y): each wall moves to the other
/// side (its distance, yaw and tilt are measured toward the robot, so they stay), pushes and commands
/// flip their y components and the yaw rate. The name gets `-mirror`. With the gait started on the
/// other foot (`[stepping] first_swing_foot`) the whole run is the mirror image.
pub fn mirror(s: &msg::Scenario) -> msg::Scenario {
    let other = |side: i32| {
        if side == msg::WallSide::Left as i32 { msg::WallSide::Right as i32 } else { msg::WallSide::Left as i32 }
    };
    let mut m = s.clone();
    m.name = format!("{}-mirror", s.name);
    for w in &mut m.walls {
        w.side = other(w.side);
    }
    for c in &mut m.commands {
        if let Some(v) = c.command.as_mut() {
            v.vy_m_s = -v.vy_m_s;
            v.wz_rad_s = -v.wz_rad_s;
        }
    }
    for p in &mut m.pushes {
        if let Some(f) = p.push.as_mut().and_then(|p| p.force_world_n.as_mut()) {
            f.y = -f.y;
        }
    }
    m
}

/// Writes a scenario in the file format (the inverse of [`parse`]; floats in Rust's shortest
/// round-trip form, so parsing the text gives the same values).
pub fn to_toml(s: &msg::Scenario) -> String {
    use std::fmt::Write;
    let f = |x: f64| format!("{x:?}");
    let mut out = String::new();
    let _ = writeln!(out, "name = {:?}", s.name);
    let _ = writeln!(out, "duration = {}", f(s.duration_s));
    let _ = writeln!(out, "controller = {:?}", s.controller);
    let _ = writeln!(out, "seed = {}", s.seed);
    for w in &s.walls {
        let side = if w.side == msg::WallSide::Left as i32 { "left" } else { "right" };
        let _ = writeln!(out, "\n[[walls]]\nside = {side:?}\ndistance = {}", f(w.distance_m));
        let _ = writeln!(out, "yaw_deg = {}\ntilt_deg = {}", f(w.yaw_deg), f(w.tilt_deg));
        let _ = writeln!(out, "length = {}\nheight = {}", f(w.length_m), f(w.height_m));
    }
    for c in &s.commands {
        let v = c.command.unwrap_or_default();
        let _ = writeln!(out, "\n[[commands]]\nt = {}", f(c.t_s));
        let _ = writeln!(out, "vx = {}\nvy = {}\nwz = {}", f(v.vx_m_s), f(v.vy_m_s), f(v.wz_rad_s));
    }
    for p in &s.pushes {
        let push = p.push.clone().unwrap_or_default();
        let force = push.force_world_n.unwrap_or_default();
        let _ = writeln!(out, "\n[[pushes]]\nt = {}", f(p.t_s));
        let _ = writeln!(out, "force = [{}, {}, {}]", f(force.x), f(force.y), f(force.z));
        let _ = writeln!(out, "height = {}\nduration = {}", f(push.height_above_com_m), f(push.duration_s));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = r#"
name = "example"
duration = 16.0
controller = "stand"
seed = 1
[[walls]]
side = "left"
distance = 0.5
yaw_deg = 0.0
tilt_deg = 5.0
length = 20.0
height = 1.2
[[commands]]
t = 0.0
vx = 0.3
vy = 0.0
wz = 0.0
[[pushes]]
t = 2.0
force = [-20.0, 30.0, 0.0]
height = 0.3
duration = 0.2
"#;

    #[test]
    fn parses_the_documented_example() {
        let s = parse(EXAMPLE, "example.toml", "x").unwrap();
        assert_eq!(s.name, "example");
        assert_eq!(s.duration_s, 16.0);
        assert_eq!(s.walls.len(), 1);
        assert_eq!(s.walls[0].side, msg::WallSide::Left as i32);
        assert_eq!(s.walls[0].tilt_deg, 5.0);
        assert_eq!(s.commands[0].command.unwrap().vx_m_s, 0.3);
        let p = s.pushes[0].push.clone().unwrap();
        assert_eq!(p.force_world_n.unwrap().y, 30.0);
        assert_eq!(p.duration_s, 0.2);
    }

    #[test]
    fn errors_name_file_line_and_field() {
        let bad = EXAMPLE.replace("tilt_deg = 5.0", "tilt_deg = 50.0");
        let e = parse(&bad, "f.toml", "x").unwrap_err().to_string();
        assert!(e.starts_with("f.toml: line 10: field `walls[0].tilt_deg`"), "{e}");

        let bad = EXAMPLE.replace("side = \"left\"", "side = \"up\"");
        let e = parse(&bad, "f.toml", "x").unwrap_err().to_string();
        assert!(e.contains("line 7") && e.contains("walls[0].side"), "{e}");

        let bad = EXAMPLE.replace("vy = 0.0", "vy = \"fast\"");
        let e = parse(&bad, "f.toml", "x").unwrap_err().to_string();
        assert!(e.contains("line 16"), "{e}");

        let bad = EXAMPLE.replace("height = 1.2", "heigth = 1.2");
        let e = parse(&bad, "f.toml", "x").unwrap_err().to_string();
        assert!(e.contains("line 12") && e.contains("heigth"), "{e}");

        let bad = EXAMPLE.replace("force = [-20.0, 30.0, 0.0]", "force = [1.0, 2.0]");
        let e = parse(&bad, "f.toml", "x").unwrap_err().to_string();
        assert!(e.contains("line 20") && e.contains("pushes[0].force"), "{e}");
    }

    #[test]
    fn written_scenarios_parse_back_to_the_same_values() {
        let s = parse(EXAMPLE, "example.toml", "x").unwrap();
        let again = parse(&to_toml(&s), "again.toml", "y").unwrap();
        // Push ids are positional ("scenario-<i>") in both.
        assert_eq!(s, again);
    }

    #[test]
    fn the_mirror_swaps_walls_and_flips_lateral_motion_and_twice_is_the_original() {
        let text = EXAMPLE.replace(
            "[[commands]]\nt = 0.0\nvx = 0.3\nvy = 0.0\nwz = 0.0",
            "[[commands]]\nt = 0.0\nvx = 0.3\nvy = 0.1\nwz = -0.4",
        );
        let s = parse(&text, "example.toml", "x").unwrap();
        let m = mirror(&s);
        assert_eq!(m.name, "example-mirror");
        assert_eq!(m.walls[0].side, msg::WallSide::Right as i32);
        assert_eq!((m.walls[0].distance_m, m.walls[0].tilt_deg), (0.5, 5.0), "measured toward the robot");
        let c = m.commands[0].command.unwrap();
        assert_eq!((c.vx_m_s, c.vy_m_s, c.wz_rad_s), (0.3, -0.1, 0.4));
        let f = m.pushes[0].push.clone().unwrap().force_world_n.unwrap();
        assert_eq!((f.x, f.y, f.z), (-20.0, -30.0, 0.0));
        let mut twice = mirror(&m);
        twice.name = s.name.clone();
        assert_eq!(twice, s);
    }

    #[test]
    fn defaults_fill_what_a_file_leaves_out() {
        let s = parse("", "empty.toml", "empty").unwrap();
        assert_eq!(s.name, "empty");
        assert_eq!(s.duration_s, DEFAULT_DURATION_S);
        assert_eq!(controller(&s), Ok(DEFAULT_CONTROLLER));
    }

    #[test]
    fn unknown_names_list_the_known_ones() {
        let root = crate::repo_root();
        let e = load(&root, "no-such-scenario").unwrap_err().to_string();
        assert!(e.contains("known scenarios") && e.contains("stand"), "{e}");
    }
}
