//! Checkpoints: the learner's whole state in one `proto::Checkpoint`, on disk and on
//! the wire. Files are written temp-then-rename, so a reader (or `--resume` after a
//! kill) only ever sees complete checkpoints.

use crate::algo::{Polyc, PolycConfig};
use anyhow::{bail, Context, Result};
use nn::{
    mlp_from_wire, mlp_to_wire, norm_from_wire, norm_to_wire, Adam, AdamState, DiagGaussian, Vector,
};
use proto::{Checkpoint, OptimizerState};
use std::path::{Path, PathBuf};

fn opt_to_wire(a: &Adam) -> OptimizerState {
    OptimizerState {
        step: a.state.step,
        lr: a.lr,
        m: a.state.m.clone(),
        v: a.state.v.clone(),
    }
}

fn opt_from_wire(o: &OptimizerState, base_lr: f32) -> Adam {
    let mut a = Adam::new(o.m.len(), base_lr);
    a.lr = o.lr;
    a.state = AdamState {
        step: o.step,
        m: o.m.clone(),
        v: o.v.clone(),
    };
    a
}

/// Everything but the counters and config, which the service owns.
pub fn to_checkpoint(
    p: &Polyc,
    run: &str,
    env: &str,
    version: u64,
    env_steps: u64,
    config_json: String,
    counters_json: String,
) -> Checkpoint {
    Checkpoint {
        run: run.to_string(),
        env: env.to_string(),
        version,
        env_steps,
        created_unix_ms: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0),
        policy: mlp_to_wire(&p.policy),
        log_std: p.dist.log_std.as_slice().to_vec(),
        value: mlp_to_wire(&p.value),
        critic: mlp_to_wire(&p.critic),
        normalizer: norm_to_wire(&p.norm),
        policy_opt: opt_to_wire(&p.policy_opt),
        value_opt: opt_to_wire(&p.value_opt),
        critic_opt: opt_to_wire(&p.critic_opt),
        beta: p.beta,
        config_json,
        counters_json,
    }
}

/// Restores nets, normaliser, optimisers and β into `p` (built with the same config).
pub fn restore(p: &mut Polyc, c: &Checkpoint) -> Result<()> {
    let policy = mlp_from_wire(&c.policy)?;
    if policy.sizes() != p.policy.sizes() {
        bail!(
            "checkpoint policy sizes {:?} differ from this configuration's {:?}",
            policy.sizes(),
            p.policy.sizes()
        );
    }
    let cfg: &PolycConfig = &p.cfg;
    p.value = mlp_from_wire(&c.value)?;
    p.critic = mlp_from_wire(&c.critic)?;
    p.policy = policy;
    p.dist = DiagGaussian {
        log_std: Vector::from_column_slice(&c.log_std),
    };
    let enabled = p.norm.enabled;
    p.norm = norm_from_wire(&c.normalizer);
    p.norm.enabled = enabled;
    p.policy_opt = opt_from_wire(&c.policy_opt, cfg.lr);
    p.value_opt = opt_from_wire(&c.value_opt, cfg.lr);
    p.critic_opt = opt_from_wire(&c.critic_opt, cfg.critic_lr);
    p.beta = c.beta;
    Ok(())
}

/// Writes `bytes` to `path` atomically: a temp file in the same directory, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path
        .parent()
        .context("checkpoint path has no parent directory")?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().and_then(|s| s.to_str()).unwrap_or("file"),
        std::process::id()
    ));
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all().ok();
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Whether `name` is one of [`write_atomic`]'s temp files, `.<file>.tmp-<pid>`.
fn is_temp_name(name: &str) -> bool {
    name.starts_with('.')
        && name
            .rsplit_once(".tmp-")
            .is_some_and(|(_, pid)| !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()))
}

/// Deletes the temp files a killed [`write_atomic`] leaves behind (in the run directory
/// and its `checkpoints/`), returning their paths. For a learner taking over a run
/// directory: it owns the directory, so no other writer can be mid-write.
pub fn remove_temp_files(run_dir: &Path) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    for dir in [run_dir.to_path_buf(), run_dir.join("checkpoints")] {
        let Ok(rd) = std::fs::read_dir(&dir) else {
            continue;
        };
        for p in rd.filter_map(|e| e.ok().map(|e| e.path())) {
            let temp = p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(is_temp_name);
            if temp && p.is_file() && std::fs::remove_file(&p).is_ok() {
                removed.push(p);
            }
        }
    }
    removed
}

/// `checkpoints/ckpt-<version, 10 digits>.bin` under the run directory.
pub fn checkpoint_path(run_dir: &Path, version: u64) -> PathBuf {
    run_dir
        .join("checkpoints")
        .join(format!("ckpt-{version:010}.bin"))
}

/// Reads and validates a checkpoint file.
pub fn load(path: &Path) -> Result<Checkpoint> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
    proto::decode::<Checkpoint>(&bytes)
        .with_context(|| format!("decoding checkpoint {}", path.display()))
}

/// The newest checkpoint in `run_dir` that decodes; broken files are skipped with a
/// warning (they can only come from outside tampering: ours are renamed into place).
pub fn load_latest(run_dir: &Path) -> Result<Option<(PathBuf, Checkpoint)>> {
    let dir = run_dir.join("checkpoints");
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return Ok(None);
    };
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("ckpt-") && n.ends_with(".bin"))
        })
        .collect();
    files.sort();
    for p in files.into_iter().rev() {
        match load(&p) {
            Ok(c) => return Ok(Some((p, c))),
            Err(e) => tracing::warn!("skipping unreadable checkpoint: {e:#}"),
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_files_of_a_killed_writer_are_removed() {
        let dir = std::env::temp_dir().join(format!("polyc-ckpt-tmp-{}", std::process::id()));
        let ck = dir.join("checkpoints");
        std::fs::create_dir_all(&ck).unwrap();
        write_atomic(&checkpoint_path(&dir, 1), b"complete").unwrap();
        let leftovers = [
            ck.join(".ckpt-0000000002.bin.tmp-4242"),
            dir.join(".config.json.tmp-17"),
        ];
        for p in &leftovers {
            std::fs::write(p, b"half").unwrap();
        }
        std::fs::write(dir.join(".hidden"), b"not ours").unwrap();
        let mut removed = remove_temp_files(&dir);
        removed.sort();
        let mut expected = leftovers.to_vec();
        expected.sort();
        assert_eq!(removed, expected);
        assert!(checkpoint_path(&dir, 1).is_file());
        assert!(dir.join(".hidden").is_file());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
