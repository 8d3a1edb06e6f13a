//! Plain serde data that job specs carry: description categories, scenario and trace-layout
//! switches, split choices. Validated by the coordinator, consumed by workers.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// A test set of the evaluation protocol, by the name results carry (`TestSetResult::name`,
/// the store's `test_set`): `random`, `1`…`5`, `obs`, `hard_<set>`.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TestSet {
    /// The random split's held-out descriptions.
    Random,
    /// One of the systematic split's five test sets.
    Systematic(u8),
    /// New observations: the training descriptions on fresh traces.
    Obs,
    /// The hard-negative control of another test set.
    Hard(Box<TestSet>),
}

impl TestSet {
    pub fn name(&self) -> String {
        match self {
            TestSet::Random => "random".into(),
            TestSet::Systematic(k) => k.to_string(),
            TestSet::Obs => "obs".into(),
            TestSet::Hard(s) => format!("hard_{}", s.name()),
        }
    }

    /// Whether this is a test set of held-out descriptions (random or systematic), not the
    /// new-observation test or a hard-negative control.
    pub fn is_held_out(&self) -> bool {
        matches!(self, TestSet::Random | TestSet::Systematic(_))
    }
}

impl fmt::Display for TestSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl FromStr for TestSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "random" => Ok(TestSet::Random),
            "obs" => Ok(TestSet::Obs),
            _ => {
                if let Some(base) = s.strip_prefix("hard_") {
                    return Ok(TestSet::Hard(Box::new(base.parse()?)));
                }
                match s.parse::<u8>() {
                    Ok(k) if (1..=5).contains(&k) => Ok(TestSet::Systematic(k)),
                    _ => Err(format!(
                        "unknown test set `{s}` (expected random, 1…5, obs or hard_<set>)"
                    )),
                }
            }
        }
    }
}

/// The four description categories (docs/spec/LANGUAGE.md §7.2). The authors' code calls `Basic` `base`.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Debug, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DescrCategory {
    Basic,
    Spatial,
    Temporal,
    SpatioTemporal,
}

impl DescrCategory {
    pub const ALL: [DescrCategory; 4] = [
        DescrCategory::Basic,
        DescrCategory::Spatial,
        DescrCategory::Temporal,
        DescrCategory::SpatioTemporal,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DescrCategory::Basic => "basic",
            DescrCategory::Spatial => "spatial",
            DescrCategory::Temporal => "temporal",
            DescrCategory::SpatioTemporal => "spatio-temporal",
        }
    }
}

impl fmt::Display for DescrCategory {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Which 30 observations a trace holds (docs/spec/ENVIRONMENT.md §9, [INFER]).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TraceLayout {
    /// The reset observation plus T − 1 steps; labels after step T − 1 (recommended).
    #[default]
    ResetPlusSteps,
    /// Observations after steps 1..=T; labels after step T.
    StepsOnly,
}

/// Which scripted-bot scenario an episode plays (docs/spec/ENVIRONMENT.md §10.1).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scenario {
    Grasp,
    Grow,
    Shake,
}

impl Scenario {
    pub const ALL: [Scenario; 3] = [Scenario::Grasp, Scenario::Grow, Scenario::Shake];

    pub fn name(self) -> &'static str {
        match self {
            Scenario::Grasp => "grasp",
            Scenario::Grow => "grow",
            Scenario::Shake => "shake",
        }
    }
}

impl FromStr for Scenario {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Scenario::ALL
            .into_iter()
            .find(|x| x.name() == s)
            .ok_or_else(|| format!("unknown scenario `{s}` (expected grasp, grow or shake)"))
    }
}

/// The two systematic-split presets (docs/spec/LANGUAGE.md §8.2–§8.3).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SystematicPreset {
    /// The authors' code: blue cat / red door / green algae; `bottom most`.
    #[default]
    Code,
    /// The paper's text: red cat / blue door / green cactus; `right of`.
    Paper,
}

/// How descriptions are split into train and test.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SplitSpec {
    /// 15 % of each category held out, drawn with `seed`.
    Random { seed: u64 },
    /// One train set and five systematic test sets.
    Systematic { preset: SystematicPreset },
}

/// The seed of the random split when none is given (the authors' seed is unknown).
pub const DEFAULT_SPLIT_SEED: u64 = 2021;

impl Default for SplitSpec {
    fn default() -> Self {
        SplitSpec::Random {
            seed: DEFAULT_SPLIT_SEED,
        }
    }
}

/// Which word list the vocabulary is built from (docs/spec/LANGUAGE.md §2.2).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VocabSource {
    /// The code's full list (D plus `you`, `center`): 53 words, V = 54.
    #[default]
    Full,
    /// The words of D only: 51 words, V = 52.
    Descriptions,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_set_names_round_trip() {
        for name in ["random", "1", "5", "obs", "hard_random", "hard_3"] {
            assert_eq!(name.parse::<TestSet>().unwrap().name(), name);
        }
        assert!("6"
            .parse::<TestSet>()
            .unwrap_err()
            .contains("unknown test set"));
        assert!(TestSet::Systematic(2).is_held_out() && !TestSet::Obs.is_held_out());
    }

    #[test]
    fn split_spec_round_trips_and_rejects_unknown_keys() {
        let s = SplitSpec::Systematic {
            preset: SystematicPreset::Paper,
        };
        let j = serde_json::to_string(&s).unwrap();
        assert_eq!(j, r#"{"kind":"systematic","preset":"paper"}"#);
        assert_eq!(serde_json::from_str::<SplitSpec>(&j).unwrap(), s);
        assert!(serde_json::from_str::<SplitSpec>(r#"{"kind":"random","seed":1,"x":2}"#).is_err());
        assert_eq!("grow".parse::<Scenario>().unwrap(), Scenario::Grow);
        assert!("jump".parse::<Scenario>().unwrap_err().contains("jump"));
    }
}

/// Everything that changes a generated dataset (issue B). A dataset is a pure function of
/// this value; its hash names the dataset's cache directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Seed of the bot episodes (episode i uses stream i).
    pub seed: u64,
    /// Observations per trace (T).
    pub episode_length: usize,
    pub layout: TraceLayout,
    /// Relative weights of the grasp, grow and shake scenarios.
    pub scenario_mix: ScenarioMix,
    /// Every description of the train and test sets gets at least this many positive traces.
    pub min_positives: usize,
    /// Share of the episodes not needed for coverage that are kept anyway (0 = none).
    pub extra_share: f64,
    /// Generation fails, naming the uncovered descriptions, past this many episodes.
    pub max_episodes: usize,
    pub split: SplitSpec,
    pub vocab: VocabSource,
    /// Traces in the new-observation test set (fresh rollouts with another seed).
    pub obs_test_traces: usize,
    /// Hard negatives stored per test description (the first ones in trace order).
    pub hard_negatives_per_description: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            seed: 0,
            episode_length: 30,
            layout: TraceLayout::default(),
            scenario_mix: ScenarioMix::default(),
            min_positives: 50,
            extra_share: 0.0,
            max_episodes: 5_000_000,
            split: SplitSpec::default(),
            vocab: VocabSource::default(),
            obs_test_traces: 20_000,
            hard_negatives_per_description: 8_000,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioMix {
    pub grasp: f64,
    pub grow: f64,
    pub shake: f64,
}

impl Default for ScenarioMix {
    fn default() -> Self {
        ScenarioMix {
            grasp: 1.0,
            grow: 1.0,
            shake: 1.0,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("data config: `{key}` = {value}: {reason}")]
pub struct ConfigError {
    pub key: &'static str,
    pub value: String,
    pub reason: &'static str,
}

impl DataConfig {
    /// Checks ranges; the error names the key and the value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |key, value: String, reason| Err(ConfigError { key, value, reason });
        if self.episode_length < 2 || self.episode_length > 1000 {
            return err(
                "episode_length",
                self.episode_length.to_string(),
                "must be in 2..=1000",
            );
        }
        let m = self.scenario_mix;
        for (key, w) in [
            ("scenario_mix.grasp", m.grasp),
            ("scenario_mix.grow", m.grow),
            ("scenario_mix.shake", m.shake),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return err(key, w.to_string(), "must be a finite weight ≥ 0");
            }
        }
        if m.grasp + m.grow + m.shake <= 0.0 {
            return err("scenario_mix", format!("{m:?}"), "needs a positive weight");
        }
        if self.min_positives == 0 {
            return err("min_positives", "0".into(), "must be ≥ 1");
        }
        if !(0.0..=1.0).contains(&self.extra_share) {
            return err(
                "extra_share",
                self.extra_share.to_string(),
                "must be in [0, 1]",
            );
        }
        if self.max_episodes == 0 {
            return err("max_episodes", "0".into(), "must be ≥ 1");
        }
        Ok(())
    }
}

/// The eight architectures (docs/spec/MODELS.md), named as in the authors' code.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Arch {
    TransformerUt,
    TransformerUtWa,
    TransformerSft,
    TransformerSftWa,
    TransformerTft,
    TransformerTftWa,
    LstmFlat,
    LstmFactored,
}

impl Arch {
    pub const ALL: [Arch; 8] = [
        Arch::TransformerUt,
        Arch::TransformerUtWa,
        Arch::TransformerSft,
        Arch::TransformerSftWa,
        Arch::TransformerTft,
        Arch::TransformerTftWa,
        Arch::LstmFlat,
        Arch::LstmFactored,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Arch::TransformerUt => "transformer_ut",
            Arch::TransformerUtWa => "transformer_ut_wa",
            Arch::TransformerSft => "transformer_sft",
            Arch::TransformerSftWa => "transformer_sft_wa",
            Arch::TransformerTft => "transformer_tft",
            Arch::TransformerTftWa => "transformer_tft_wa",
            Arch::LstmFlat => "lstm_flat",
            Arch::LstmFactored => "lstm_factored",
        }
    }

    pub fn is_lstm(self) -> bool {
        matches!(self, Arch::LstmFlat | Arch::LstmFactored)
    }

    pub fn word_aggregation(self) -> bool {
        matches!(
            self,
            Arch::TransformerUtWa | Arch::TransformerSftWa | Arch::TransformerTftWa
        )
    }
}

impl fmt::Display for Arch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Arch {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Arch::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Arch::ALL.iter().map(|a| a.name()).collect();
                format!(
                    "unknown architecture `{s}` (expected one of {})",
                    names.join(", ")
                )
            })
    }
}

/// The spatial-first Transformer as coded (the default) or as the paper describes it.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SftVariant {
    #[default]
    Coded,
    Paper,
}

/// What builds one model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub arch: Arch,
    pub hidden: usize,
    pub layers: usize,
    /// Transformers only; must divide `hidden`.
    #[serde(default = "default_heads")]
    pub heads: usize,
    #[serde(default = "default_dropout")]
    pub dropout: f64,
    #[serde(default)]
    pub sft_variant: SftVariant,
    /// One-hot width V (54 for the full vocabulary).
    #[serde(default = "default_vocab")]
    pub vocab_size: usize,
}

fn default_heads() -> usize {
    8
}
fn default_dropout() -> f64 {
    0.1
}
fn default_vocab() -> usize {
    54
}

impl ModelConfig {
    pub fn new(arch: Arch, hidden: usize, layers: usize, heads: usize) -> ModelConfig {
        ModelConfig {
            arch,
            hidden,
            layers,
            heads,
            dropout: 0.1,
            sft_variant: SftVariant::Coded,
            vocab_size: 54,
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |key, value: String, reason| Err(ConfigError { key, value, reason });
        if self.hidden == 0 || !self.hidden.is_multiple_of(2) {
            return err("hidden", self.hidden.to_string(), "must be even and > 0");
        }
        if self.layers == 0 {
            return err("layers", "0".into(), "must be ≥ 1");
        }
        if !self.arch.is_lstm() && (self.heads == 0 || !self.hidden.is_multiple_of(self.heads)) {
            return err("heads", self.heads.to_string(), "must divide hidden");
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return err("dropout", self.dropout.to_string(), "must be in [0, 1)");
        }
        if self.vocab_size < 2 {
            return err("vocab_size", self.vocab_size.to_string(), "must be ≥ 2");
        }
        Ok(())
    }

    /// Trainable parameters by the closed forms of docs/spec/MODELS.md §8.
    pub fn parameter_count(&self) -> usize {
        let (h, l, v) = (self.hidden, self.layers, self.vocab_size);
        let tf = l * (6 * h * h + 10 * h) + 2 * h;
        let base = 5 * h * h + (v + 54) * h + 1;
        let lstm = |i: usize| 4 * h * (i + h) + 8 * h + (l - 1) * (8 * h * h + 8 * h);
        match self.arch {
            Arch::TransformerUt => base + tf,
            Arch::TransformerUtWa | Arch::TransformerSft | Arch::TransformerTft => base + 2 * tf,
            Arch::TransformerSftWa | Arch::TransformerTftWa => base + 3 * tf,
            Arch::LstmFlat => lstm(v) + lstm(120) + 2 * h * h + 2 * h + 1,
            Arch::LstmFactored => 44 * h + lstm(v) + lstm(h) + 5 * h * h + 2 * h + 1,
        }
    }
}
