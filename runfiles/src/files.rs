//! Files of a run directory: checkpoints under `checkpoints/`, and one atomic writer
//! for everything (checkpoints, `summary.json`, `config.json`, pictures).

use anyhow::{bail, Context, Result};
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
        if proto::failpoint::armed_for("torn-write:") {
            // A kill here leaves a temp file holding half the bytes: the torn write.
            let half = bytes.len() / 2;
            f.write_all(&bytes[..half])
                .and_then(|()| f.sync_all())
                .with_context(|| format!("writing {}", tmp.display()))?;
            proto::failpoint::hit(&format!("torn-write:{name}"));
            f.write_all(&bytes[half..])
                .with_context(|| format!("writing {}", tmp.display()))?;
        } else {
            f.write_all(bytes)
                .with_context(|| format!("writing {}", tmp.display()))?;
        }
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

/// An append-only log of one JSON record per line (`metrics.jsonl`, `eval.jsonl`,
/// `certificates.jsonl`). Opening it cuts off a half-written last line a killed writer
/// left (logged), and each record goes out in one `write`, so a kill cannot glue two
/// records into one line.
pub struct JsonLines {
    file: std::fs::File,
    path: PathBuf,
}

impl JsonLines {
    /// Opens (creating) the log at `path` for appending, after [`drop_torn_last_line`].
    pub fn open(path: &Path) -> Result<Self> {
        if let Some(cut) = drop_torn_last_line(path)? {
            tracing::warn!(
                "dropped {cut} bytes of a half-written last line of {}, left by a writer that was killed",
                path.display()
            );
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Appends `record` (one line of JSON, no newline) and its newline in one write.
    pub fn append(&mut self, record: &str) -> Result<()> {
        let line = format!("{record}\n");
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .with_context(|| format!("appending to {}", self.path.display()))
    }
}

/// Cuts an append-only log of lines (`metrics.jsonl`) back to its last complete line,
/// returning how many bytes of a half-written last line it dropped (`None` when the
/// file is whole or missing). A writer killed mid-line leaves such a tail; appending
/// after it would glue two records into one line no reader can parse.
pub fn drop_torn_last_line(path: &Path) -> Result<Option<u64>> {
    use std::io::{Read, Seek, SeekFrom};
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    // Only a regular file can hold a torn line: a device in its place (`/dev/full`,
    // `/dev/null`) is left alone, and never read (`/dev/full` reads zeros for ever).
    if !meta.is_file() || meta.len() == 0 {
        return Ok(None);
    }
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    let len = meta.len();
    // Back from the end in blocks until a newline: the last line is short, so one
    // block read is the usual cost however long the log is.
    let mut end = len;
    let mut keep = 0u64;
    let mut buf = vec![0u8; 4096];
    while end > 0 {
        let start = end.saturating_sub(buf.len() as u64);
        let block = &mut buf[..(end - start) as usize];
        f.seek(SeekFrom::Start(start))
            .and_then(|_| f.read_exact(block))
            .with_context(|| format!("reading {}", path.display()))?;
        if end == len && block.last() == Some(&b'\n') {
            return Ok(None);
        }
        if let Some(i) = block.iter().rposition(|&b| b == b'\n') {
            keep = start + i as u64 + 1;
            break;
        }
        end = start;
    }
    f.set_len(keep)
        .and_then(|()| f.sync_all())
        .with_context(|| format!("truncating {}", path.display()))?;
    Ok(Some(len - keep))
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

/// SHA-256 of `bytes`, lower-case hex: the identity of a checkpoint's content, which a
/// certificate names so it can be checked against the file it claims to be about.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The lock a learner holds on its run directory for as long as it runs: an advisory
/// `flock` on `learner.lock`, which the kernel releases when the process ends however it
/// ends (a `kill -9` included), so a stale lock never blocks a resume. It catches two
/// learners on one directory that cannot see each other's Zenoh claims (different
/// networks, a shared disk).
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

/// Takes [`RunLock`] on `run_dir` (created if missing), recording `holder` (who this
/// learner is) in the file once it holds it. If another process holds it, the error
/// names the file and that holder; nothing in the directory is changed.
pub fn lock_run_dir(run_dir: &Path, holder: &str) -> Result<RunLock> {
    std::fs::create_dir_all(run_dir)
        .with_context(|| format!("creating run directory {}", run_dir.display()))?;
    let path = run_dir.join("learner.lock");
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let other = std::fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "another learner holds the lock on run directory {} ({}: {}); stop it first, \
                 or choose another --run",
                run_dir.display(),
                path.display(),
                other.trim()
            );
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("locking {}", path.display()));
        }
    }
    use std::io::Seek;
    file.set_len(0)
        .and_then(|()| file.seek(std::io::SeekFrom::Start(0)).map(|_| ()))
        .and_then(|()| file.write_all(holder.as_bytes()))
        .and_then(|()| file.sync_all())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(RunLock { _file: file })
}

/// `weights-high-water.json` in the run directory: the highest policy version any
/// learner of the run has published, and by which incarnation. The learner writes it
/// (atomically) *before* it publishes a version, so after a `kill -9` it is at least
/// the newest version anyone saw, and a resumed learner continues above it rather than
/// publishing a version number again with other weights.
pub fn high_water_path(run_dir: &Path) -> PathBuf {
    run_dir.join("weights-high-water.json")
}

/// The recorded high-water version, `None` when no learner of this run has recorded one
/// (a new run, or one from before the file existed). A file that does not parse is an
/// error: it is only ever replaced whole, so it was damaged from outside, and guessing
/// could reuse a version.
pub fn read_high_water(run_dir: &Path) -> Result<Option<u64>> {
    let path = high_water_path(run_dir);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let json: serde_json::Value = serde_json::from_slice(&bytes).with_context(|| {
        format!(
            "parsing {} (delete it only if no learner of this run published weights)",
            path.display()
        )
    })?;
    json.get("version")
        .and_then(serde_json::Value::as_u64)
        .map(Some)
        .with_context(|| format!("{} holds no integer \"version\": {json}", path.display()))
}

/// Records `version` (published by `incarnation`) as the run's high-water mark.
pub fn write_high_water(run_dir: &Path, version: u64, incarnation: u64) -> Result<()> {
    let json = serde_json::json!({
        "version": version,
        "incarnation": proto::status::incarnation_hex(incarnation),
    });
    write_atomic(&high_water_path(run_dir), json.to_string().as_bytes())
}

/// Reads and validates a checkpoint file.
pub fn load(path: &Path) -> Result<Checkpoint> {
    load_with_digest(path).map(|(c, _)| c)
}

/// Reads and validates a checkpoint file, with the SHA-256 of the bytes it decoded.
pub fn load_with_digest(path: &Path) -> Result<(Checkpoint, String)> {
    let bytes =
        std::fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
    let c = proto::decode::<Checkpoint>(&bytes)
        .with_context(|| format!("decoding checkpoint {}", path.display()))?;
    Ok((c, sha256_hex(&bytes)))
}

/// The newest checkpoint in `run_dir` that decodes; broken files are skipped with a
/// warning (they can only come from outside tampering or another protocol version:
/// ours are renamed into place). `None` only when the directory holds no checkpoint
/// file at all: when files are there and none decodes it is an error, because a caller
/// that took the run for new would overwrite them.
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
    let mut newest_error = None;
    let count = files.len();
    for (_, p) in files.into_iter().rev() {
        match load(&p) {
            Ok(c) => return Ok(Some((p, c))),
            Err(e) => {
                tracing::warn!("skipping unreadable checkpoint: {e:#}");
                newest_error.get_or_insert(e);
            }
        }
    }
    match newest_error {
        None => Ok(None),
        Some(e) => Err(e.context(format!(
            "none of the {count} checkpoint file(s) in {} can be read (the newest error \
             is below); they are left as they are: move them away to start the run \
             again, or use a polyc that reads them",
            dir.display()
        ))),
    }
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
    fn a_half_written_last_line_is_dropped_and_whole_lines_kept() {
        let dir = scratch("torn-line");
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("metrics.jsonl");
        assert_eq!(drop_torn_last_line(&p).unwrap(), None, "missing file");
        std::fs::write(&p, b"{\"v\":1}\n{\"v\":2}\n").unwrap();
        assert_eq!(drop_torn_last_line(&p).unwrap(), None, "whole file");
        std::fs::write(&p, b"{\"v\":1}\n{\"v\":2}\n{\"v\":").unwrap();
        assert_eq!(drop_torn_last_line(&p).unwrap(), Some(5));
        assert_eq!(std::fs::read(&p).unwrap(), b"{\"v\":1}\n{\"v\":2}\n");
        std::fs::write(&p, b"{\"v\"").unwrap();
        assert_eq!(drop_torn_last_line(&p).unwrap(), Some(4));
        assert_eq!(std::fs::read(&p).unwrap(), b"");
        // A long log whose torn tail is longer than one read block.
        let mut long = b"{\"v\":1}\n".repeat(2000);
        let whole = long.len();
        long.extend(std::iter::repeat_n(b'x', 10_000));
        std::fs::write(&p, &long).unwrap();
        assert_eq!(drop_torn_last_line(&p).unwrap(), Some(10_000));
        assert_eq!(std::fs::read(&p).unwrap().len(), whole);
        // A device in the log's place is not read (`/dev/full` never ends) nor cut.
        for dev in ["/dev/full", "/dev/null"] {
            if Path::new(dev).exists() {
                assert_eq!(drop_torn_last_line(Path::new(dev)).unwrap(), None, "{dev}");
            }
        }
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
        std::fs::write(checkpoint_path(&dir, 5), b"PLYC").unwrap();
        // Files there and none readable: an error naming the directory and the newest
        // file, never "no checkpoint" (a new run would overwrite them).
        let e = format!("{:#}", load_latest(&dir).unwrap_err());
        assert!(
            e.contains("none of the 2 checkpoint file(s)")
                && e.contains("ckpt-0000000005.bin")
                && e.contains(&dir.join("checkpoints").display().to_string()),
            "{e}"
        );
        assert_eq!(std::fs::read(checkpoint_path(&dir, 5)).unwrap(), b"PLYC");
        let e = load(&checkpoint_path(&dir, 3)).unwrap_err();
        assert!(
            format!("{e:#}").contains("decoding checkpoint")
                && format!("{e:#}").contains("ckpt-0000000003.bin"),
            "{e:#}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A small valid checkpoint whose policy parameters hold `marker` (and nothing else
    /// in the encoding does), so a test can find those bytes in the file.
    fn checkpoint(version: u64, marker: f32) -> Checkpoint {
        let mlp = |sizes: Vec<u32>, fill: f32| proto::MlpWeights {
            params: vec![fill; proto::MlpWeights::expected_params(&sizes) as usize],
            sizes,
        };
        let opt = |n: usize| proto::OptimizerState {
            step: 0,
            lr: 1e-3,
            m: vec![0.0; n],
            v: vec![0.0; n],
        };
        let policy = mlp(vec![3, 4, 1], marker);
        let value = mlp(vec![3, 4, 1], 0.0);
        let critic = mlp(vec![3, 4, 1], 0.0);
        Checkpoint {
            run: "r".into(),
            env: "pendulum".into(),
            incarnation: 7,
            version,
            env_steps: 100 * version,
            created_unix_ms: 0,
            policy_opt: opt(policy.params.len() + 1),
            value_opt: opt(value.params.len()),
            critic_opt: opt(critic.params.len()),
            policy,
            log_std: vec![0.0],
            value,
            critic,
            normalizer: proto::Normalizer {
                mean: vec![0.0; 3],
                var: vec![1.0; 3],
                count: 1.0,
                clip: 10.0,
            },
            beta: 0.5,
            config_json: "{}".into(),
            counters_json: "{}".into(),
            squashed: None,
            off_policy: None,
        }
    }

    #[test]
    fn a_bit_flip_in_the_newest_checkpoint_falls_back_to_the_one_before() {
        let dir = scratch("flip");
        let older = checkpoint(4, 0.25);
        write_atomic(&checkpoint_path(&dir, 4), &proto::encode(&older)).unwrap();
        let marker = 0.123_f32;
        let mut bytes = proto::encode(&checkpoint(5, marker));
        // Flip the lowest mantissa bit of one policy weight: still a finite number of
        // the right shape, so only the checksum can tell.
        let at = bytes
            .windows(4)
            .position(|w| w == marker.to_le_bytes())
            .expect("the marker weight is in the encoding");
        bytes[at] ^= 1;
        std::fs::write(checkpoint_path(&dir, 5), &bytes).unwrap();

        let e = load(&checkpoint_path(&dir, 5)).unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("checksum mismatch") && msg.contains("ckpt-0000000005.bin"),
            "{msg}"
        );
        let (path, loaded) = load_latest(&dir).unwrap().expect("checkpoint 4 loads");
        assert_eq!(path, checkpoint_path(&dir, 4));
        assert_eq!(loaded, older);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_high_water_mark_round_trips_and_a_damaged_one_is_an_error() {
        let dir = scratch("high-water");
        assert_eq!(read_high_water(&dir).unwrap(), None);
        write_high_water(&dir, 49, 0xabc).unwrap();
        assert_eq!(read_high_water(&dir).unwrap(), Some(49));
        let text = std::fs::read_to_string(high_water_path(&dir)).unwrap();
        assert!(text.contains("0000000000000abc"), "{text}");
        std::fs::write(high_water_path(&dir), b"{\"vers").unwrap();
        let e = format!("{:#}", read_high_water(&dir).unwrap_err());
        assert!(e.contains("weights-high-water.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn sha256_is_the_standard_digest() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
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
