//! Files of a run directory: checkpoints under `checkpoints/`, and one atomic writer
//! for everything (checkpoints, `summary.json`, `config.json`, pictures).

use anyhow::{Context, Result};
use proto::Checkpoint;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically: a temp file in the same directory (created if
/// missing; a bare file name means the current directory), fsync, rename. A reader
/// sees the old file or the new one, never half of one; a crash leaves at most a temp
/// file named as [`is_temp_name`] recognises.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .and_then(|s| s.to_str())
        .with_context(|| format!("{} names no file", path.display()))?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let written = (|| {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))?;
        // Without it a power loss after the rename can leave an empty file in place.
        f.sync_all()
            .with_context(|| format!("syncing {}", tmp.display()))?;
        drop(f);
        std::fs::rename(&tmp, path)
            .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
    })();
    if written.is_err() {
        // A failed write leaves nothing behind for a later reader to trip over.
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Whether `name` is one of [`write_atomic`]'s temp files, `.<file>.tmp-<pid>`.
pub fn is_temp_name(name: &str) -> bool {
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

/// `checkpoints/ckpt-<version, 10 digits>.bin` under the run directory: the names sort
/// by version.
pub fn checkpoint_path(run_dir: &Path, version: u64) -> PathBuf {
    run_dir
        .join("checkpoints")
        .join(format!("ckpt-{version:010}.bin"))
}

/// The version in a checkpoint file name (`ckpt-<digits>.bin`, as [`checkpoint_path`]
/// writes it); `None` for any other name.
pub fn checkpoint_version(file_name: &str) -> Option<u64> {
    let digits = file_name.strip_prefix("ckpt-")?.strip_suffix(".bin")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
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
    let mut files: Vec<(u64, PathBuf)> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| {
            let v = checkpoint_version(p.file_name()?.to_str()?)?;
            Some((v, p))
        })
        .collect();
    files.sort();
    for (_, p) in files.into_iter().rev() {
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

    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("polyc-runfiles-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn temp_files_of_a_killed_writer_are_removed() {
        let dir = scratch("tmp");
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

    #[test]
    fn write_atomic_replaces_whole_files_and_leaves_no_temp() {
        let dir = scratch("atomic");
        let p = dir.join("deep").join("summary.json");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        let names: Vec<String> = std::fs::read_dir(p.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["summary.json"]);
        // A directory in the way is an error naming the path, not a panic.
        let e = write_atomic(&dir.join("deep"), b"x").unwrap_err();
        assert!(format!("{e:#}").contains("deep"), "{e:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn load_latest_skips_broken_files_and_names_what_it_could_not_read() {
        let dir = scratch("latest");
        assert!(load_latest(&dir).unwrap().is_none());
        std::fs::create_dir_all(dir.join("checkpoints")).unwrap();
        std::fs::write(checkpoint_path(&dir, 3), b"garbage").unwrap();
        assert!(load_latest(&dir).unwrap().is_none());
        let e = load(&checkpoint_path(&dir, 3)).unwrap_err();
        assert!(
            format!("{e:#}").contains("decoding checkpoint")
                && format!("{e:#}").contains("ckpt-0000000003.bin"),
            "{e:#}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn checkpoint_names_round_trip() {
        let p = checkpoint_path(Path::new("run"), 42);
        let name = p.file_name().unwrap().to_str().unwrap();
        assert_eq!(name, "ckpt-0000000042.bin");
        assert_eq!(checkpoint_version(name), Some(42));
        for other in [
            "ckpt-.bin",
            "ckpt-12x.bin",
            "ckpt-1.bin.tmp-3",
            "summary.json",
            "ckpt--1.bin",
        ] {
            assert_eq!(checkpoint_version(other), None, "{other}");
        }
    }
}
