//! Atomic file replacement: write a temporary file beside the target, fsync it, rename it over
//! the target and fsync the directory, so a reader (or a restart after a crash) sees either the
//! old file or the new one whole, never a half-written one.
//!
//! The temporary file is named after the target and the writer's pid (`NAME.PID.tmp`), so one
//! left by a process that was killed can be told from one being written now and removed
//! ([`remove_stale_temps`]).

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// The directory holding `path` (`.` for a bare file name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// The temporary file this process writes `path` through: `NAME.PID.tmp` beside it.
pub fn temp_path(path: &Path) -> io::Result<PathBuf> {
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?;
    let mut tmp_name = name.to_os_string();
    tmp_name.push(format!(".{}.tmp", std::process::id()));
    Ok(parent_dir(path).join(tmp_name))
}

/// Replace `path` with `contents` atomically.
pub fn write_atomic(path: &Path, contents: &[u8]) -> io::Result<()> {
    let dir = parent_dir(path);
    let tmp_path = temp_path(path)?;
    let result = (|| {
        let mut file = File::create(&tmp_path)?;
        file.write_all(contents)?;
        file.sync_all()?;
        fs::rename(&tmp_path, path)?;
        // The rename is durable only once the directory entry is on disk.
        File::open(&dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp_path);
    }
    result
}

/// Create `path` with `contents`, never replacing an existing file (`AlreadyExists` then): the
/// contents are written and fsynced under the temporary name, then hard-linked to `path`, which
/// fails if `path` exists, so `path` appears whole or not at all. Where the filesystem has no
/// hard links, `path` is created exclusively (`O_EXCL`) and written in place.
pub fn write_new(path: &Path, contents: &[u8]) -> io::Result<()> {
    let dir = parent_dir(path);
    let tmp_path = temp_path(path)?;
    let linked = (|| {
        let mut file = File::create(&tmp_path)?;
        file.write_all(contents)?;
        file.sync_all()?;
        fs::hard_link(&tmp_path, path)
    })();
    let _ = fs::remove_file(&tmp_path);
    match linked {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => return Err(e),
        Err(_) => {
            let written = (|| {
                let mut file = fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .open(path)?;
                file.write_all(contents)?;
                file.sync_all()
            })();
            if let Err(e) = written {
                if e.kind() != io::ErrorKind::AlreadyExists {
                    let _ = fs::remove_file(path);
                }
                return Err(e);
            }
        }
    }
    File::open(&dir)?.sync_all()
}

/// Whether a process with this pid exists (`kill(pid, 0)`; EPERM means it exists).
fn process_exists(pid: i32) -> bool {
    use nix::errno::Errno;
    use nix::sys::signal::kill;
    use nix::unistd::Pid;
    pid > 0 && !matches!(kill(Pid::from_raw(pid), None), Err(Errno::ESRCH))
}

/// Remove the temporary files of `path` ([`temp_path`]) left by processes that no longer run
/// (killed while writing), and ones named with this process's own pid (left by an earlier
/// process that had the same pid). Returns the files removed.
pub fn remove_stale_temps(path: &Path) -> io::Result<Vec<PathBuf>> {
    let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
        return Ok(Vec::new());
    };
    remove_stale_temps_where(path, |target| target == name)
}

/// [`remove_stale_temps`] for every target beside `path` whose name starts with `prefix` (the
/// files of a family, such as numbered backups).
pub fn remove_stale_temps_of(path: &Path, prefix: &str) -> io::Result<Vec<PathBuf>> {
    remove_stale_temps_where(path, |target| target.starts_with(prefix))
}

/// Remove the stale temporary files (`TARGET.PID.tmp`, [`remove_stale_temps`]) in the directory
/// of `path` whose target name `wanted` accepts.
fn remove_stale_temps_where(
    path: &Path,
    wanted: impl Fn(&str) -> bool,
) -> io::Result<Vec<PathBuf>> {
    let own = std::process::id() as i32;
    let mut removed = Vec::new();
    for entry in fs::read_dir(parent_dir(path))? {
        let entry = entry?;
        let file_name = entry.file_name();
        let Some(pid) = file_name
            .to_str()
            .and_then(|n| n.strip_suffix(".tmp"))
            .and_then(|n| n.rsplit_once('.'))
            .filter(|(target, _)| wanted(target))
            .and_then(|(_, pid)| pid.parse::<i32>().ok())
        else {
            continue;
        };
        if pid == own || !process_exists(pid) {
            fs::remove_file(entry.path())?;
            removed.push(entry.path());
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file_and_leaves_no_temporary() {
        let dir = std::env::temp_dir().join(format!("stu-atomic-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let target = dir.join("state.bin");
        write_atomic(&target, b"first version, longer").unwrap();
        write_atomic(&target, b"second").unwrap();
        assert_eq!(fs::read(&target).unwrap(), b"second");
        let leftovers: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty());
        assert!(write_atomic(&dir.join("missing-dir/x"), b"x").is_err());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_new_file_is_created_whole_and_never_replaces_one() {
        let dir = std::env::temp_dir().join(format!("stu-atomic-new-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let target = dir.join("backup.bin");
        write_new(&target, b"first").unwrap();
        let again = write_new(&target, b"second").unwrap_err();
        assert_eq!(again.kind(), io::ErrorKind::AlreadyExists);
        assert_eq!(fs::read(&target).unwrap(), b"first");
        let names: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names, ["backup.bin"]);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn stale_temporaries_of_dead_processes_are_removed_live_ones_kept() {
        let dir = std::env::temp_dir().join(format!("stu-atomic-stale-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let target = dir.join("model.ckpt");
        // A child that has exited and been reaped: its pid names no process (until reused,
        // which a just-reaped pid is not within this test).
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let parent = std::os::unix::process::parent_id(); // alive: the test runner's parent
        let files = [
            (format!("model.ckpt.{dead}.tmp"), true),
            (format!("model.ckpt.{}.tmp", std::process::id()), true),
            (format!("model.ckpt.{parent}.tmp"), false),
            ("model.ckpt.notapid.tmp".to_string(), false),
            (format!("other.ckpt.{dead}.tmp"), false),
            ("model.ckpt".to_string(), false),
        ];
        for (name, _) in &files {
            fs::write(dir.join(name), b"x").unwrap();
        }
        let mut removed = remove_stale_temps(&target).unwrap();
        removed.sort();
        let mut expected: Vec<PathBuf> = files
            .iter()
            .filter(|(_, stale)| *stale)
            .map(|(n, _)| dir.join(n))
            .collect();
        expected.sort();
        assert_eq!(removed, expected);
        for (name, stale) in &files {
            assert_eq!(dir.join(name).exists(), !stale, "{name}");
        }
        fs::remove_dir_all(&dir).unwrap();
    }
}
