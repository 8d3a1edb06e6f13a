//! Datasets at small scale: coverage, labels against a direct replay, thread-count
//! independence, the store's round trip and its refusals, and the sampler.

use groundlab_shared::spec::{DataConfig, SplitSpec, SystematicPreset};
use groundlab_worker::data::generate::{episode, obs_seed, target_descriptions};
use groundlab_worker::data::{generate, store, Batch, Dataset, Generated, Sampler};
use groundlab_worker::grammar::{descriptions, Split, Vocab};
use std::sync::OnceLock;

fn small_config() -> DataConfig {
    DataConfig {
        min_positives: 2,
        obs_test_traces: 300,
        hard_negatives_per_description: 50,
        ..Default::default()
    }
}

fn small() -> &'static Generated {
    static G: OnceLock<Generated> = OnceLock::new();
    G.get_or_init(|| generate(&small_config(), Some(2), &mut |_| {}).unwrap())
}

/// A scratch directory, removed when the test passes.
fn tmpdir(name: &str) -> groundlab_tests::Scratch {
    groundlab_tests::Scratch::new("groundlab-ds", name)
}

#[test]
fn every_description_is_covered() {
    let g = small();
    let target = target_descriptions(&g.split);
    assert_eq!(target.count(), 2672);
    let pos = g.traces.positives();
    for d in target.ones() {
        assert!(
            pos[d].len() >= 2,
            "`{}` has {} positives",
            descriptions().get(d as u16).text,
            pos[d].len()
        );
    }
    assert!(
        g.traces.n < g.episodes_run,
        "pruning kept {} of {}",
        g.traces.n,
        g.episodes_run
    );
}

#[test]
fn labels_and_observations_agree_with_a_direct_replay() {
    let g = small();
    let cfg = small_config();
    for k in (0..g.traces.n).step_by(g.traces.n / 40 + 1) {
        let e = episode(&cfg, cfg.seed, g.traces.episode[k] as u64);
        assert_eq!(g.traces.labels_of(k), e.labels, "trace {k}");
        let (mut body, mut objs) = (Vec::new(), Vec::new());
        e.write_observations(&mut body, &mut objs);
        let (mut o2, mut b2) = (vec![0f32; objs.len()], vec![0f32; body.len()]);
        g.traces.expand_into(k, &mut o2, &mut b2);
        assert_eq!((o2, b2), (objs, body), "trace {k} observations");
    }
    let o = obs_seed(&cfg);
    let e = episode(&cfg, o, 7);
    assert_eq!(g.obs_test.labels_of(7), e.labels);
}

#[test]
fn output_is_identical_on_one_and_two_threads() {
    let a = generate(&small_config(), Some(1), &mut |_| {}).unwrap();
    let b = small();
    assert_eq!(a.episodes_run, b.episodes_run);
    assert_eq!(a.traces, b.traces);
    assert_eq!(a.obs_test, b.obs_test);
    assert_eq!(a.hard_negatives, b.hard_negatives);
}

#[test]
fn store_round_trip_reuse_and_refusals() {
    let cache = tmpdir("store");
    let cfg = small_config();
    let g = small();
    let dir = store::save(&cache, &cfg, g).unwrap();
    assert_eq!(
        dir.file_name().unwrap().to_str().unwrap(),
        store::config_hash(&cfg)
    );
    let ds = Dataset::load(&dir).unwrap();
    assert_eq!(ds.traces, g.traces);
    assert_eq!(ds.obs_test, g.obs_test);
    assert_eq!(ds.split, g.split);
    assert_eq!(ds.hard_negatives.len(), g.hard_negatives.len());
    // Same config → same directory, reused; another config → another directory.
    assert_eq!(store::save(&cache, &cfg, g).unwrap(), dir);
    let other = DataConfig {
        seed: 1,
        ..cfg.clone()
    };
    assert_ne!(store::config_hash(&other), store::config_hash(&cfg));
    assert_eq!(
        store::config_hash(&DataConfig {
            max_episodes: 7,
            ..cfg.clone()
        }),
        store::config_hash(&cfg)
    );

    // A corrupted byte is refused, naming the file.
    let copy = |name: &str| {
        let c = cache.join(name);
        std::fs::create_dir_all(&c).unwrap();
        for f in std::fs::read_dir(&dir).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), c.join(f.file_name())).unwrap();
        }
        c
    };
    let bad = copy("corrupt");
    let p = bad.join(store::TRACES_FILE);
    let mut bytes = std::fs::read(&p).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&p, &bytes).unwrap();
    let e = Dataset::load(&bad).err().unwrap().to_string();
    assert!(
        e.contains("traces.safetensors") && e.contains("checksum"),
        "{e}"
    );
    // A truncated file too.
    let short = copy("truncated");
    let p = short.join(store::OBS_FILE);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    let e = Dataset::load(&short).err().unwrap().to_string();
    assert!(
        e.contains("obs_test.safetensors") && e.contains("truncated"),
        "{e}"
    );
    // Another format version.
    let old = copy("version");
    let mp = old.join(store::MANIFEST);
    let text = std::fs::read_to_string(&mp).unwrap().replacen(
        "\"format_version\": 1",
        "\"format_version\": 99",
        1,
    );
    std::fs::write(&mp, text).unwrap();
    let e = Dataset::load(&old).err().unwrap().to_string();
    assert!(e.contains("manifest.json") && e.contains("99"), "{e}");

    // A directory in the dataset's place without a manifest (a leftover) is replaced.
    let cache2 = tmpdir("store-leftover");
    let place = cache2.join(store::config_hash(&cfg));
    std::fs::create_dir_all(&place).unwrap();
    std::fs::write(place.join("partial.bin"), b"half").unwrap();
    // And what writers killed mid-save left: this host's dead writer's temporary goes (the
    // pid is above the kernel's ceiling, never alive); another node's stays, its writer may
    // be alive there.
    let host = groundlab_shared::leftovers::host();
    let dead = cache2.join(format!(".tmp-abc-0-4194305@{host}"));
    std::fs::create_dir(&dead).unwrap();
    std::fs::write(dead.join(store::TRACES_FILE), b"half a dataset").unwrap();
    let remote = cache2.join(".tmp-abc-0-4194305@some-other-node");
    std::fs::create_dir(&remote).unwrap();
    let dir2 = store::save(&cache2, &cfg, g).unwrap();
    assert_eq!(dir2, place);
    assert!(!place.join("partial.bin").exists());
    assert_eq!(Dataset::load(&dir2).unwrap().traces, g.traces);
    assert!(!dead.exists(), "a dead writer's temporary is removed");
    assert!(remote.exists(), "another host's is left");
    let names: Vec<String> = std::fs::read_dir(&*cache2)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') && n != ".tmp-abc-0-4194305@some-other-node")
        .collect();
    assert!(names.is_empty(), "nothing else left behind: {names:?}");
}

#[test]
fn split_sizes_recorded_in_the_dataset() {
    let g = small();
    assert_eq!(g.split.train.len(), 2273);
    assert_eq!(g.split.tests[0].ids.len(), 399);
    let s = Split::new(SplitSpec::Systematic {
        preset: SystematicPreset::Paper,
    });
    assert_eq!(s.train.len(), 1547);
    // Hard negatives are negatives that match the rule, in trace order, capped.
    for (d, list) in &g.hard_negatives {
        assert!(list.len() <= 50);
        assert!(list.windows(2).all(|w| w[0] < w[1]));
        assert!(list
            .iter()
            .all(|&t| !g.traces.label(t as usize, *d as usize)));
    }
}

#[test]
fn eval_sets_take_the_first_positives_and_negatives() {
    let g = small();
    let pos = g.traces.positives();
    let d = g.split.tests[0].ids[0];
    let (p, n) = Dataset::eval_set(&g.traces, &pos[d as usize], d, 100, 0.2);
    assert_eq!(p.len(), pos[d as usize].len().min(10));
    assert_eq!(
        p.len() + n.len(),
        100.min(p.len() + g.traces.n - pos[d as usize].len())
    );
    assert_eq!(p, pos[d as usize][..p.len()].to_vec());
    let all_neg: Vec<u32> = (0..g.traces.n as u32)
        .filter(|&i| !g.traces.label(i as usize, d as usize))
        .collect();
    assert_eq!(n, all_neg[..n.len()].to_vec());
}

#[test]
fn sampler_is_seeded_distinct_and_consistent() {
    let cache = tmpdir("sampler");
    let cfg = small_config();
    let dir = store::save(&cache, &cfg, small()).unwrap();
    let ds = Dataset::load(&dir).unwrap();
    let vocab = Vocab::new(cfg.vocab);
    let mut a = Sampler::new(&ds, &vocab, 0.1, 5);
    let mut b = Sampler::new(&ds, &vocab, 0.1, 5);
    let (mut ba, mut bb) = (Batch::default(), Batch::default());
    let mut positives = 0usize;
    let rounds = 20;
    for _ in 0..rounds {
        a.next_batch(512, &mut ba);
        b.next_batch(512, &mut bb);
        assert_eq!(ba, bb);
        let mut seen = ba.descriptions.clone();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 512, "distinct descriptions");
        for k in 0..512 {
            let (d, t) = (ba.descriptions[k], ba.traces[k]);
            assert!(ds.split.train.binary_search(&d).is_ok());
            assert_eq!(ba.labels[k] == 1.0, ds.traces.label(t as usize, d as usize));
        }
        positives += ba.labels.iter().filter(|&&y| y == 1.0).count();
    }
    let rate = positives as f64 / (512 * rounds) as f64;
    assert!((0.08..0.12).contains(&rate), "positive rate {rate}");
    assert_eq!(ba.objs.len(), 512 * 30 * 3 * 39);
    assert_eq!(ba.descr.len(), 512 * 8 * 54);
    let mut c = Sampler::new(&ds, &vocab, 0.1, 6);
    let mut bc = Batch::default();
    c.next_batch(512, &mut bc);
    assert_ne!(bc.descriptions, ba.descriptions);
}
