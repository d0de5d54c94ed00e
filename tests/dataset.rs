//! Dataset tests: determinism across --envs, resume, shard k/n + merge, the reader's
//! (s, a, r, s', done) against the shards, bad input, and the Python snippet.

use grasplab::collect::{CollectOpts, CollectSpec, collect, merge};
use grasplab::config::{Scene, SimConfig};
use grasplab::dataset::{DatasetReader, Manifest, stats};
use grasplab::sim::{PolicyConfig, PolicyKind};
use rand::SeedableRng;
use std::path::{Path, PathBuf};

mod common;
use common::gpu;

fn spec(trajectories: u64, policy: PolicyKind) -> CollectSpec {
    CollectSpec {
        sim: SimConfig {
            scene: Scene::Multi,
            resolution: 16,
            ..Default::default()
        },
        policy,
        policy_cfg: PolicyConfig::default(),
        trajectories,
        shard_trajectories: 9,
        seed: 7,
    }
}

fn opts(out: &Path, envs: u32) -> CollectOpts {
    CollectOpts {
        out: out.to_path_buf(),
        envs,
        shard: (0, 1),
        resume: false,
        force: false,
        progress: false,
    }
}

/// (file name, CRC-32) of every shard, sorted.
fn shard_bytes(dir: &Path) -> Vec<(String, u32)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().into_string().unwrap())
        .filter(|n| n.starts_with("shard-"))
        .map(|n| {
            (
                n.clone(),
                crc32fast::hash(&std::fs::read(dir.join(&n)).unwrap()),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn same_seed_same_bytes_whatever_envs_on_both_paths() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(30, PolicyKind::Mixed);
    let a = d.path().join("a");
    let b = d.path().join("b");
    let m = collect(&s, &opts(&a, 7), None).unwrap();
    collect(&s, &opts(&b, 13), None).unwrap();
    assert_eq!(m.trajectories, 30);
    assert_eq!(m.shards.len(), 4);
    assert_eq!(shard_bytes(&a), shard_bytes(&b));
    if let Some(c) = gpu() {
        let g1 = d.path().join("g1");
        let g2 = d.path().join("g2");
        collect(&s, &opts(&g1, 5), Some(c.clone())).unwrap();
        collect(&s, &opts(&g2, 32), Some(c)).unwrap();
        assert_eq!(shard_bytes(&g1), shard_bytes(&g2));
        // the GPU and CPU datasets agree on outcomes (images differ only by float rounding)
        let ra = DatasetReader::open(&a).unwrap();
        let rg = DatasetReader::open(&g1).unwrap();
        let (ta, tg) = (ra.trajectories(), rg.trajectories());
        let same = ta.iter().zip(&tg).filter(|(x, y)| x == y).count();
        assert!(same >= 29, "{same} of 30 trajectories agree");
    }
}

#[test]
fn resume_after_interruption_is_byte_identical() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(40, PolicyKind::Random);
    let full = d.path().join("full");
    collect(&s, &opts(&full, 16), None).unwrap();
    // simulate an interruption: the last two shards and the manifest never got written
    let cut = d.path().join("cut");
    collect(&s, &opts(&cut, 16), None).unwrap();
    std::fs::remove_file(cut.join("manifest.json")).unwrap();
    std::fs::remove_file(cut.join("shard-00004.safetensors")).unwrap();
    std::fs::remove_file(cut.join("shard-00003.safetensors")).unwrap();
    std::fs::write(cut.join("shard-00003.safetensors.123.tmp"), b"partial").unwrap();
    // without --resume the directory is refused
    let e = collect(&s, &opts(&cut, 16), None).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");
    let mut o = opts(&cut, 3);
    o.resume = true;
    collect(&s, &o, None).unwrap();
    assert_eq!(shard_bytes(&full), shard_bytes(&cut));
    assert_eq!(
        Manifest::load(&full).unwrap().shards,
        Manifest::load(&cut).unwrap().shards
    );
    // a different dataset in the same directory is refused, --force replaces it
    let other = spec(41, PolicyKind::Random);
    let e = collect(&other, &opts(&cut, 16), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("different dataset"), "{e}");
    let mut f = opts(&cut, 16);
    f.force = true;
    assert_eq!(collect(&other, &f, None).unwrap().trajectories, 41);
}

#[test]
fn shard_parts_merge_into_the_full_dataset() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(50, PolicyKind::Expert);
    let full = d.path().join("full");
    collect(&s, &opts(&full, 64), None).unwrap();
    let mut parts: Vec<PathBuf> = Vec::new();
    for k in 0..3 {
        let p = d.path().join(format!("part{k}"));
        let mut o = opts(&p, 8);
        o.shard = (k, 3);
        let m = collect(&s, &o, None).unwrap();
        assert_eq!(m.part, format!("{k}/3"));
        parts.push(p);
    }
    // an incomplete set of parts is refused
    let e = merge(&d.path().join("bad"), &parts[..2], false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing"), "{e}");
    let merged = d.path().join("merged");
    let m = merge(&merged, &parts, false).unwrap();
    assert_eq!(m.trajectories, 50);
    assert_eq!(shard_bytes(&full), shard_bytes(&merged));
    assert_eq!(Manifest::load(&full).unwrap().shards, m.shards);
    let st = stats(&DatasetReader::open(&merged).unwrap());
    assert!(st.success_rate > 0.85, "expert success {}", st.success_rate);
}

#[test]
fn reader_returns_consistent_transitions() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(20, PolicyKind::Random);
    let dir = d.path().join("r");
    collect(&s, &opts(&dir, 20), None).unwrap();
    let r = DatasetReader::open(&dir).unwrap();
    let n = r.len();
    let all: Vec<u64> = (0..n).collect();
    let b = r.gather(&all);
    let per = 4 * 16 * 16;
    let st = stats(&r);
    assert_eq!(st.transitions, n);
    assert_eq!(
        st.reward_sum,
        b.reward.iter().map(|&v| v as f64).sum::<f64>()
    );
    assert_eq!(b.done.iter().filter(|&&v| v == 1.0).count(), 20);
    for i in 0..n as usize - 1 {
        if b.done[i] == 0.0 {
            assert_eq!(
                b.next_obs[i * per..(i + 1) * per],
                b.obs[(i + 1) * per..(i + 2) * per],
                "s' of {i}"
            );
            assert_eq!(b.timestep[i + 1], b.timestep[i] + 1.0);
        } else {
            assert_eq!(b.timestep.get(i + 1).copied().unwrap_or(0.0), 0.0);
        }
        assert!(
            b.action[i * 4..i * 4 + 4]
                .iter()
                .all(|a| (-1.0..=1.0).contains(a))
        );
        assert!(
            b.obs[i * per..(i + 1) * per]
                .iter()
                .all(|v| (0.0..=1.0).contains(v))
        );
    }
    // rewards only on final steps
    for i in 0..n as usize {
        if b.reward[i] != 0.0 {
            assert_eq!(b.done[i], 1.0);
        }
    }
    // sampling and the upload to burn
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let batch = r.sample(32, &mut rng);
    let t = batch.to_tensors(&burn::tensor::Device::flex());
    assert_eq!(t.obs.dims(), [32, 4, 16, 16]);
    assert_eq!(t.action.dims(), [32, 4]);
    let host: f32 = batch.reward.iter().sum();
    assert_eq!(t.reward.sum().into_scalar::<f32>(), host);
}

#[test]
fn corrupted_or_missing_data_gives_clear_errors() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(20, PolicyKind::Random);
    let dir = d.path().join("c");
    collect(&s, &opts(&dir, 20), None).unwrap();
    // truncated shard
    let f = dir.join("shard-00001.safetensors");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let err = DatasetReader::open(&dir).err().unwrap();
    assert!(
        matches!(err, grasplab::Error::Checksum { .. }),
        "its own variant: {err:?}"
    );
    let e = err.to_string();
    assert!(
        e.contains("shard-00001.safetensors") && e.contains("checksum") && !e.contains("config"),
        "{e}"
    );
    // flipped byte, same size
    let mut b2 = bytes.clone();
    b2[bytes.len() - 10] ^= 0xff;
    std::fs::write(&f, &b2).unwrap();
    let e = DatasetReader::open(&dir).err().unwrap().to_string();
    assert!(
        e.contains("shard-00001.safetensors") && e.contains("crc32"),
        "{e}"
    );
    std::fs::write(&f, &bytes).unwrap();
    DatasetReader::open(&dir).unwrap();
    // manifest that does not match its shards
    let mp = dir.join("manifest.json");
    let text = std::fs::read_to_string(&mp).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
    m["transitions"] = serde_json::json!(1);
    std::fs::write(&mp, m.to_string()).unwrap();
    let e = DatasetReader::open(&dir).err().unwrap().to_string();
    assert!(
        e.contains("manifest.json") && e.contains("transitions"),
        "{e}"
    );
    // missing directory
    let e = DatasetReader::open(&d.path().join("nope"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nope"), "{e}");
    // a non-dataset directory is never written into
    let junk = d.path().join("junk");
    std::fs::create_dir(&junk).unwrap();
    std::fs::write(junk.join("notes.txt"), b"mine").unwrap();
    let e = collect(&s, &opts(&junk, 4), None).unwrap_err().to_string();
    assert!(e.contains("not a grasplab dataset"), "{e}");
    assert_eq!(std::fs::read_dir(&junk).unwrap().count(), 1);
}

#[test]
fn python_snippet_in_the_docs_reads_a_shard() {
    // An optional tool: without python3 + numpy + safetensors the test says so and passes,
    // except under CI (CI=true), where .ci/run installs them and their absence is a failure.
    let have = std::process::Command::new("python3")
        .args(["-c", "import numpy, safetensors"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have {
        assert!(
            std::env::var("CI").map_or(true, |v| v != "true"),
            "CI must provide python3 with numpy and safetensors"
        );
        eprintln!(
            "python3 with numpy and safetensors not found; the docs' Python reader is not checked (pip install numpy safetensors)"
        );
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("py");
    collect(&spec(12, PolicyKind::Random), &opts(&dir, 12), None).unwrap();
    let doc = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/dataset-format.md"
    ))
    .unwrap();
    let start = doc.find("<!-- python-snippet -->").unwrap();
    let end = doc.find("<!-- /python-snippet -->").unwrap();
    let block = &doc[start..end];
    let code: String = block
        .lines()
        .skip_while(|l| !l.starts_with("```python"))
        .skip(1)
        .take_while(|l| !l.starts_with("```"))
        .map(|l| l.to_string() + "\n")
        .collect();
    assert!(code.lines().count() <= 5, "the snippet is at most 5 lines");
    let code = code.replace("DATASET", dir.to_str().unwrap());
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(&code)
        .output()
        .expect("python3");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = Manifest::load(&dir).unwrap();
    let t = m.shards[0].transitions;
    assert!(
        stdout.starts_with(&format!("({t}, 3, 16, 16) uint16 ({t}, 4)")),
        "{stdout}"
    );
    // the last two numbers: terminated + truncated = the trajectories
    let last: Vec<u64> = stdout
        .split_whitespace()
        .rev()
        .take(2)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(last[0] + last[1], m.shards[0].trajectories, "{stdout}");
}

#[test]
fn typed_spec_reads_old_specs_rejects_unknown_keys_and_writes_sorted_keys() {
    use grasplab::dataset::DatasetSpec;
    let mut sim = serde_json::to_value(grasplab::config::SimConfig::default()).unwrap();
    // written before these keys existed
    sim.as_object_mut().unwrap().remove("action_frame");
    sim.as_object_mut().unwrap().remove("close_on_palm");
    let v = serde_json::json!({
        "format": "grasplab", "format_version": 1, "sim": sim, "policy": "random",
        "policy_cfg": serde_json::to_value(PolicyConfig::default()).unwrap(),
        "trajectories": 10, "shard_trajectories": 5, "seed": 3, "part": "all",
    });
    let s: DatasetSpec = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(s.sim.action_frame, grasplab::config::ActionFrame::World);
    assert!(
        !s.sim.close_on_palm,
        "an old spec closed only at grasp height or t_max"
    );
    assert_eq!(s.sim_semantics, 1, "a spec without the field is version 1");
    assert_eq!(s.behaviour_policy(), Some(PolicyKind::Random));
    assert_eq!(s.learned_checkpoint, None);
    // written back: the sorted-key JSON of the untyped spec (plus the keys it lacked)
    let mut want = v.clone();
    want["sim"]["action_frame"] = "world".into();
    want["sim"]["close_on_palm"] = false.into();
    want["sim_semantics"] = 1.into();
    assert_eq!(s.to_json(), serde_json::to_string_pretty(&want).unwrap());
    let mut bad = v;
    bad["polcy"] = "random".into();
    let e = serde_json::from_value::<DatasetSpec>(bad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("polcy"), "{e}");
}

#[test]
fn format_v2_keeps_terminated_and_truncated_apart_and_v1_still_loads() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("v2");
    // the uniform policy mostly runs to t_max: both kinds of ends occur (one shard of 9)
    collect(&spec(9, PolicyKind::Uniform), &opts(&dir, 9), None).unwrap();
    let m = Manifest::load(&dir).unwrap();
    assert_eq!(m.format_version, 2);
    let shard = dir.join(&m.shards[0].file);
    let bytes = std::fs::read(&shard).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let flag = |n: &str| st.tensor(n).unwrap().data().to_vec();
    let (done, term, trunc) = (flag("done"), flag("terminated"), flag("truncated"));
    let ts: Vec<i32> = bytemuck::pod_collect_to_vec(st.tensor("timestep").unwrap().data());
    let t_max = spec(9, PolicyKind::Uniform).sim.t_max as i32;
    let (mut n_term, mut n_trunc) = (0, 0);
    for i in 0..done.len() {
        assert_eq!(done[i], term[i] | trunc[i]);
        assert_eq!(term[i] & trunc[i], 0);
        if trunc[i] == 1 {
            // truncation happens at the step limit only
            assert_eq!(ts[i] + 1, t_max);
            n_trunc += 1;
        }
        n_term += term[i] as usize;
    }
    assert!(
        n_trunc > 0,
        "the uniform policy runs some episodes to t_max"
    );
    assert_eq!((n_term + n_trunc) as u64, m.shards[0].trajectories);
    // the same data written as format 1: no terminated / truncated, header grasplab/1
    let v1 = d.path().join("v1");
    std::fs::create_dir_all(&v1).unwrap();
    let tensors: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "terminated" && n != "truncated")
        .collect();
    let mut meta = std::collections::HashMap::new();
    meta.insert("format".to_string(), "grasplab/1".to_string());
    let old = safetensors::serialize(tensors, Some(meta)).unwrap();
    std::fs::write(v1.join(&m.shards[0].file), &old).unwrap();
    for f in ["collect.json", "manifest.json"] {
        let text = std::fs::read_to_string(dir.join(f)).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        let spec = if f == "manifest.json" {
            v["format_version"] = 1.into();
            v["shards"][0]["crc32"] = format!("{:08x}", crc32fast::hash(&old)).into();
            v["shards"][0]["bytes"] = (old.len() as u64).into();
            &mut v["spec"]
        } else {
            &mut v
        };
        spec["format_version"] = 1.into();
        std::fs::write(v1.join(f), serde_json::to_string_pretty(&v).unwrap()).unwrap();
    }
    let r = DatasetReader::open(&v1).unwrap();
    assert_eq!(r.manifest.format_version, 1);
    assert_eq!(r.manifest.transitions, m.transitions);
    // a v1 and a v2 part of one dataset do not merge
    let e = grasplab::collect::merge(&d.path().join("m"), &[dir.clone(), v1.clone()], false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("different dataset"), "{e}");
}

/// The committed action logs of learned-policy datasets rebuild byte for byte into the
/// manifests their records name: this machine's simulator computes every logged episode's
/// bits as the one that collected them did. One log of each origin and scene: a replay
/// buffer's single-scene episodes (any (env, episode) keys) and a trained actor's
/// multi-scene collection (episode 0 of env k). On a CPU of another kind than the
/// collection's this is the cross-kind check the logs rest on.
#[test]
fn committed_action_logs_rebuild_to_their_records() {
    use grasplab::action_log::{ActionLog, rebuild};
    for name in ["single_replay", "multi_drqv2"] {
        let folder = Path::new("results/datasets32");
        let rec: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(folder.join(format!("{name}.json"))).unwrap(),
        )
        .unwrap();
        let want = rec["manifest_crc32"].as_str().unwrap();
        let log = ActionLog::load(&folder.join(format!("{name}.actions.safetensors"))).unwrap();
        assert_eq!(log.env.len(), 20_000, "{name}");
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join(name);
        let r = rebuild(&log, &out, 4096, false, false).unwrap();
        assert_eq!(r.manifest_crc32, want, "{name}");
        let crc = crc32fast::hash(&std::fs::read(out.join("manifest.json")).unwrap());
        assert_eq!(format!("{crc:08x}"), want, "{name}");
        // the shards the manifest names are the ones written
        Manifest::load(&out).unwrap().verify(&out).unwrap();
    }
}
