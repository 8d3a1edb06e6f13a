//! Dataset generation (docs/spec/EXPERIMENTS.md §1, docs/spec/ENVIRONMENT.md §10): play bot episodes until every
//! description of the train and test sets has `min_positives` positive traces, keeping an
//! episode only when it is needed for that coverage (plus an optional random share of the
//! rest); then the new-observation test set and the hard negatives.
//!
//! The pruning rule [INFER]: episodes are considered in index order; an episode is kept iff
//! one of its true descriptions (among the train and test descriptions) still has fewer than
//! `min_positives` kept positives, or its own seeded draw falls under `extra_share`.
//! Generation stops at the first episode after which every description is covered. Episode
//! i is played from stream i of the configured seed, and the decisions are sequential, so the
//! output does not depend on the thread count.

use super::traces::Traces;
use crate::env::{Colour, ObjType, COLOURS, N_OBJECTS};
use crate::episode::bot::{play, BotConfig, Episode};
use crate::grammar::hard_negatives::is_hard_negative;
use crate::grammar::{descriptions, DBits, DescrId, Split, N_DESCRIPTIONS};
use crate::rng::{mix_seed, Seeded, Source};
use groundlab_shared::spec::{DataConfig, Scenario};
use rayon::prelude::*;

/// Episodes played per parallel round.
const CHUNK: usize = 8192;
const SCENARIO_STREAM: u64 = 0x5CE0;
const EXTRA_STREAM: u64 = 0xE87A;
const OBS_SEED: u64 = 0x000B_5E57;

/// The seed of the new-observation rollouts: fresh episodes, never those of the training set.
pub fn obs_seed(cfg: &DataConfig) -> u64 {
    mix_seed(cfg.seed, OBS_SEED)
}

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error(transparent)]
    Config(#[from] groundlab_shared::spec::ConfigError),
    #[error(
        "after {episodes} episodes (max_episodes), {} descriptions still have fewer than {min} positive traces, e.g. {}",
        missing.len(),
        missing.iter().take(5).map(|(t, n)| format!("`{t}` ({n})")).collect::<Vec<_>>().join(", ")
    )]
    Uncovered {
        episodes: usize,
        min: usize,
        missing: Vec<(String, usize)>,
    },
    #[error("cannot start {0} worker threads: {1}")]
    Threads(usize, String),
}

/// Stages reported to a progress callback.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Progress {
    /// Episodes played so far, and descriptions still below `min_positives`.
    Coverage {
        episodes: usize,
        kept: usize,
        uncovered: usize,
    },
    ObsTest {
        done: usize,
        total: usize,
    },
    HardNegatives {
        done: usize,
        total: usize,
    },
}

pub struct Generated {
    pub traces: Traces,
    pub obs_test: Traces,
    pub episodes_run: usize,
    pub split: Split,
    /// Per test description (in id order), its first hard negatives in trace order.
    pub hard_negatives: Vec<(DescrId, Vec<u32>)>,
}

fn bot_config(cfg: &DataConfig) -> BotConfig {
    BotConfig {
        length: cfg.episode_length,
        layout: cfg.layout,
    }
}

fn scenario_of(cfg: &DataConfig, seed: u64, i: u64) -> Scenario {
    let m = cfg.scenario_mix;
    let total = m.grasp + m.grow + m.shake;
    let u = Seeded::new(mix_seed(seed, SCENARIO_STREAM), i).uniform() * total;
    if u < m.grasp {
        Scenario::Grasp
    } else if u < m.grasp + m.grow {
        Scenario::Grow
    } else {
        Scenario::Shake
    }
}

/// Episode `i` of a dataset played from `seed`.
pub fn episode(cfg: &DataConfig, seed: u64, i: u64) -> Episode {
    play(seed, i, Some(scenario_of(cfg, seed, i)), &bot_config(cfg))
}

/// The descriptions a dataset must cover: the train set and every test set.
pub fn target_descriptions(split: &Split) -> DBits {
    let mut t = DBits::default();
    for &d in split.train.iter().chain(split.test_union().iter()) {
        t.set(d as usize);
    }
    t
}

/// Generates a dataset on `threads` threads (None: rayon's default).
pub fn generate(
    cfg: &DataConfig,
    threads: Option<usize>,
    progress: &mut (dyn FnMut(Progress) + Send),
) -> Result<Generated, GenerateError> {
    cfg.validate()?;
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        builder = builder.num_threads(n);
    }
    let pool = builder
        .build()
        .map_err(|e| GenerateError::Threads(threads.unwrap_or(0), e.to_string()))?;
    pool.install(|| generate_in_pool(cfg, progress))
}

fn generate_in_pool(
    cfg: &DataConfig,
    progress: &mut (dyn FnMut(Progress) + Send),
) -> Result<Generated, GenerateError> {
    let split = Split::new(cfg.split);
    let target = target_descriptions(&split);
    let min = cfg.min_positives as u32;
    let mut counts = vec![0u32; N_DESCRIPTIONS];
    let mut uncovered = target.count();
    let mut traces = Traces::with_capacity(64 * 1024, cfg.episode_length);
    let mut next = 0usize;
    'outer: while uncovered > 0 {
        if next >= cfg.max_episodes {
            let d = descriptions();
            let mut missing: Vec<(String, usize)> = target
                .ones()
                .filter(|&i| counts[i] < min)
                .map(|i| (d.get(i as DescrId).text.clone(), counts[i] as usize))
                .collect();
            missing.sort_by_key(|(_, n)| *n);
            return Err(GenerateError::Uncovered {
                episodes: next,
                min: cfg.min_positives,
                missing,
            });
        }
        let end = (next + CHUNK).min(cfg.max_episodes);
        let eps: Vec<Episode> = (next..end)
            .into_par_iter()
            .map(|i| episode(cfg, cfg.seed, i as u64))
            .collect();
        for (k, e) in eps.iter().enumerate() {
            let i = next + k;
            let labels = e.labels.and(&target);
            let needed = labels.ones().any(|d| counts[d] < min);
            let extra = !needed
                && cfg.extra_share > 0.0
                && Seeded::new(mix_seed(cfg.seed, EXTRA_STREAM), i as u64).uniform()
                    < cfg.extra_share;
            if needed || extra {
                traces.push(e, i as u32);
                for d in labels.ones() {
                    counts[d] += 1;
                    if counts[d] == min {
                        uncovered -= 1;
                    }
                }
                if uncovered == 0 {
                    next = i + 1;
                    break 'outer;
                }
            }
        }
        next = end;
        progress(Progress::Coverage {
            episodes: next,
            kept: traces.n,
            uncovered,
        });
    }
    progress(Progress::Coverage {
        episodes: next,
        kept: traces.n,
        uncovered: 0,
    });

    let obs_seed = obs_seed(cfg);
    let mut obs_test = Traces::with_capacity(cfg.obs_test_traces, cfg.episode_length);
    let mut done = 0;
    while done < cfg.obs_test_traces {
        let end = (done + CHUNK).min(cfg.obs_test_traces);
        let eps: Vec<Episode> = (done..end)
            .into_par_iter()
            .map(|i| episode(cfg, obs_seed, i as u64))
            .collect();
        for (k, e) in eps.iter().enumerate() {
            obs_test.push(e, (done + k) as u32);
        }
        done = end;
        progress(Progress::ObsTest {
            done,
            total: cfg.obs_test_traces,
        });
    }

    let tests = split.test_union();
    let hard_negatives = hard_negative_lists(&traces, &tests, cfg.hard_negatives_per_description);
    progress(Progress::HardNegatives {
        done: tests.len(),
        total: tests.len(),
    });
    Ok(Generated {
        traces,
        obs_test,
        episodes_run: next,
        split,
        hard_negatives,
    })
}

/// Scene objects of trace `i` as (type, colour) pairs.
pub fn scene_of(traces: &Traces, i: usize) -> [(ObjType, Colour); N_OBJECTS] {
    std::array::from_fn(|o| {
        (
            ObjType(traces.kinds[i * N_OBJECTS + o]),
            COLOURS[traces.colours[i * N_OBJECTS + o] as usize],
        )
    })
}

fn hard_negative_lists(traces: &Traces, tests: &[DescrId], cap: usize) -> Vec<(DescrId, Vec<u32>)> {
    let labels: Vec<DBits> = (0..traces.n)
        .into_par_iter()
        .map(|i| traces.labels_of(i))
        .collect();
    let scenes: Vec<_> = (0..traces.n).map(|i| scene_of(traces, i)).collect();
    tests
        .par_iter()
        .map(|&w| {
            let list: Vec<u32> = (0..traces.n)
                .filter(|&i| is_hard_negative(w, &scenes[i], &labels[i]))
                .take(cap)
                .map(|i| i as u32)
                .collect();
            (w, list)
        })
        .collect()
}
