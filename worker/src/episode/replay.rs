//! Replays episodes recorded from the authors' environment (the golden-trace JSONL format:
//! the initial scene, then per step the action and the animals' random draws), injecting the
//! recorded draws in place of the generator, and reports every step's state and true
//! descriptions.

use crate::env::{Colour, ObjType, ObjectSpec, World, N_OBJECTS};
use crate::grammar::{descriptions, Labeller};
use crate::rng::Replay;
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
#[error("line {line}: {message}")]
pub struct ReplayError {
    pub line: usize,
    pub message: String,
}

/// One episode as recorded. Fields of the recording that the replay does not need (the
/// expected states) are accepted and ignored here; tests compare them.
#[derive(Debug, Deserialize)]
pub struct RecordedEpisode {
    pub episode: u64,
    pub initial: RecordedScene,
    #[serde(default)]
    pub initial_instant: Option<Vec<String>>,
    pub steps: Vec<RecordedStep>,
}

#[derive(Debug, Deserialize)]
pub struct RecordedScene {
    pub agent: [f64; 2],
    pub gripper: f64,
    pub objects: Vec<RecordedObject>,
}

#[derive(Debug, Deserialize)]
pub struct RecordedObject {
    #[serde(rename = "type")]
    pub kind: String,
    pub color: String,
    pub x: f64,
    pub y: f64,
    pub size: f64,
    #[serde(default)]
    pub rgb: Option<[f64; 3]>,
    #[serde(default)]
    pub direction: Option<[f64; 2]>,
    #[serde(default)]
    pub grasped: Option<bool>,
    #[serde(default)]
    pub grow: Option<bool>,
    #[serde(default)]
    pub shake: Option<bool>,
}

#[derive(Debug, Deserialize)]
pub struct RecordedStep {
    pub t: usize,
    pub action: [f64; 3],
    pub animal_draws: Vec<Vec<f64>>,
    #[serde(default)]
    pub agent: Option<[f64; 2]>,
    #[serde(default)]
    pub gripper: Option<f64>,
    #[serde(default)]
    pub objects: Option<Vec<RecordedObject>>,
    #[serde(default, rename = "true_D")]
    pub true_d: Option<Vec<String>>,
}

/// The replay's output for one step.
#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct StepOut {
    pub t: usize,
    pub agent: [f64; 2],
    pub gripper: f64,
    pub objects: Vec<ObjectOut>,
    #[serde(rename = "true_D")]
    pub true_d: Vec<String>,
}

#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct ObjectOut {
    pub x: f64,
    pub y: f64,
    pub size: f64,
    pub grasped: bool,
    pub grow: bool,
    pub shake: bool,
}

#[derive(Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeOut {
    pub episode: u64,
    pub steps: Vec<StepOut>,
}

/// Parses one JSONL line (1-based `line` for messages); errors name the JSON path.
pub fn parse_line(text: &str, line: usize) -> Result<RecordedEpisode, ReplayError> {
    let de = &mut serde_json::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        ReplayError {
            line,
            message: format!("field `{path}`: {}", e.into_inner()),
        }
    })
}

/// The world at reset for a recorded scene (validated).
pub fn initial_world(rec: &RecordedEpisode, line: usize) -> Result<World, ReplayError> {
    let err = |message: String| ReplayError { line, message };
    let sc = &rec.initial;
    if sc.agent != [0.0, 0.0] || sc.gripper != -1.0 {
        return Err(err(format!(
            "field `initial`: the agent always starts at (0, 0) with the gripper open; got {:?}, gripper {}",
            sc.agent, sc.gripper
        )));
    }
    if sc.objects.len() != N_OBJECTS {
        return Err(err(format!(
            "field `initial.objects`: {} objects, expected {N_OBJECTS}",
            sc.objects.len()
        )));
    }
    let mut specs = Vec::with_capacity(N_OBJECTS);
    for (i, o) in sc.objects.iter().enumerate() {
        let kind = ObjType::from_name(&o.kind).ok_or_else(|| {
            err(format!(
                "field `initial.objects[{i}].type`: unknown type `{}`",
                o.kind
            ))
        })?;
        let colour = Colour::from_name(&o.color).ok_or_else(|| {
            err(format!(
                "field `initial.objects[{i}].color`: unknown colour `{}`",
                o.color
            ))
        })?;
        let direction = match (kind.is_animal(), o.direction) {
            (true, Some(d)) => Some(d),
            (true, None) => {
                return Err(err(format!(
                    "field `initial.objects[{i}].direction`: an animal needs a direction"
                )));
            }
            (false, _) => None,
        };
        specs.push(ObjectSpec {
            kind,
            colour,
            rgb: o.rgb.unwrap_or([0.0; 3]),
            pos: [o.x, o.y],
            size: o.size,
            direction,
        });
    }
    let specs: [ObjectSpec; N_OBJECTS] = specs.try_into().expect("length checked");
    Ok(World::from_objects(specs))
}

/// Replays one recorded episode.
pub fn replay(rec: &RecordedEpisode, line: usize) -> Result<EpisodeOut, ReplayError> {
    let mut world = initial_world(rec, line)?;
    let mut labeller = Labeller::new(&world);
    let d = descriptions();
    let mut steps = Vec::with_capacity(rec.steps.len());
    for (k, st) in rec.steps.iter().enumerate() {
        let mut src = Replay::new(st.animal_draws.iter().flatten().copied().collect());
        world.step(st.action, &mut src);
        let (unused, underflow) = src.finish();
        if unused > 0 || underflow {
            let given: usize = st.animal_draws.iter().map(Vec::len).sum();
            return Err(ReplayError {
                line,
                message: format!(
                    "field `steps[{k}].animal_draws` (t = {}): {given} draws recorded, but the free animals {}",
                    st.t,
                    if underflow { "needed more".to_string() } else { format!("used {}", given - unused) }
                ),
            });
        }
        labeller.observe(&world);
        let labels = labeller.true_descriptions();
        steps.push(StepOut {
            t: st.t,
            agent: world.agent,
            gripper: world.gripper,
            objects: world
                .objects
                .iter()
                .map(|o| ObjectOut {
                    x: o.pos[0],
                    y: o.pos[1],
                    size: o.size,
                    grasped: o.grasped,
                    grow: o.grow,
                    shake: o.shake,
                })
                .collect(),
            true_d: d.texts(&labels).map(str::to_string).collect(),
        });
    }
    Ok(EpisodeOut {
        episode: rec.episode,
        steps,
    })
}

/// Replays every non-empty line of a JSONL text, calling `emit` with each result in order.
pub fn replay_all(
    input: impl std::io::BufRead,
    mut emit: impl FnMut(EpisodeOut) -> std::io::Result<()>,
) -> Result<usize, Box<dyn std::error::Error + Send + Sync>> {
    let mut n = 0;
    for (i, text) in input.lines().enumerate() {
        let text = text?;
        if text.trim().is_empty() {
            continue;
        }
        let rec = parse_line(&text, i + 1)?;
        emit(replay(&rec, i + 1)?)?;
        n += 1;
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn malformed_lines_name_line_and_field() {
        let e = parse_line(r#"{"episode": 1, "initial": {"agent": [0,0], "gripper": -1, "objects": []}, "steps": [{"t": 1, "action": [0, "x", 0], "animal_draws": []}]}"#, 7)
            .unwrap_err();
        assert_eq!(e.line, 7);
        assert!(e.to_string().contains("steps[0].action"), "{e}");
        let e = parse_line(r#"{"episode": 1, "steps": []}"#, 3).unwrap_err();
        assert!(e.to_string().contains("initial"), "{e}");
        let rec = parse_line(
            r#"{"episode": 1, "initial": {"agent": [0,0], "gripper": -1, "objects": [
                {"type": "dragon", "color": "red", "x": 0, "y": 0, "size": 0.2}]}, "steps": []}"#,
            2,
        )
        .unwrap();
        let e = initial_world(&rec, 2).unwrap_err();
        assert!(e.to_string().contains("expected 3"), "{e}");
    }
}
