//! Reading a file the user named: regular files only, the size checked
//! before a byte is read.
//!
//! Owns the one rule every command follows for the files it reads (bundle
//! manifest and parts, PNG frames, episode measurements, vehicle configs,
//! DBCs, mappings, candump logs): the file is opened non-blocking, so a
//! FIFO without a writer or a device never blocks the caller; it must be a
//! regular file (a FIFO, a directory or `/dev/zero` is refused by kind);
//! its size is compared with the caller's limit before it is read, and the
//! read itself stops one byte past the limit, so a file that grows while it
//! is read is refused too. Start-up code only: it allocates and does I/O;
//! never on the tick, never panics.

use std::fs::{File, Metadata};
use std::io::Read;
use std::path::{Path, PathBuf};

/// One KiB.
pub const KIB: u64 = 1024;
/// One MiB.
pub const MIB: u64 = 1024 * KIB;

/// Why a file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// It could not be opened or read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// It is not a regular file.
    #[error("{path}: not a regular file ({kind})")]
    NotRegular {
        /// The file.
        path: PathBuf,
        /// What it is instead (`a FIFO`, `a directory`, ...).
        kind: &'static str,
    },
    /// An output folder to be replaced holds a file the command did not write.
    #[error(
        "{path}: holds {name:?}, which this command does not write; refusing to replace the folder (choose an empty or new one)"
    )]
    Foreign {
        /// The folder.
        path: PathBuf,
        /// The first such entry.
        name: String,
    },
    /// It is larger than the caller reads.
    #[error("{path}: {bytes} bytes, more than the {limit} bytes this reads")]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size (at least; a growing file stops being read at the limit).
        bytes: u64,
        /// The limit.
        limit: u64,
    },
}

impl FileError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            FileError::Io { path, .. }
            | FileError::NotRegular { path, .. }
            | FileError::Foreign { path, .. }
            | FileError::TooLarge { path, .. } => path,
        }
    }

    /// What is wrong, without the path (for a caller whose own error names
    /// the file already).
    pub fn problem(&self) -> String {
        let text = self.to_string();
        let prefix = format!("{}: ", self.path().display());
        text.strip_prefix(&prefix)
            .map_or(text.clone(), str::to_string)
    }
}

/// What a non-regular file is, for the error.
fn kind(meta: &Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a plain file"
    }
}

/// Open `path` for reading without blocking, and check that it is a regular
/// file of at most `limit` bytes. Symbolic links are followed: what they
/// point to is checked.
pub fn open(path: &Path, limit: u64) -> Result<(File, u64), FileError> {
    use std::os::unix::fs::OpenOptionsExt;
    let io = |source| FileError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK | libc::O_CLOEXEC)
        .open(path)
        .map_err(io)?;
    let meta = file.metadata().map_err(io)?;
    if !meta.is_file() {
        return Err(FileError::NotRegular {
            path: path.to_path_buf(),
            kind: kind(&meta),
        });
    }
    if meta.len() > limit {
        return Err(FileError::TooLarge {
            path: path.to_path_buf(),
            bytes: meta.len(),
            limit,
        });
    }
    Ok((file, meta.len()))
}

/// The bytes of a regular file of at most `limit` bytes.
pub fn read(path: &Path, limit: u64) -> Result<Vec<u8>, FileError> {
    let (file, len) = open(path, limit)?;
    let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    file.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|source| FileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    if bytes.len() as u64 > limit {
        return Err(FileError::TooLarge {
            path: path.to_path_buf(),
            bytes: bytes.len() as u64,
            limit,
        });
    }
    Ok(bytes)
}

/// The text of a regular UTF-8 file of at most `limit` bytes.
pub fn read_to_string(path: &Path, limit: u64) -> Result<String, FileError> {
    String::from_utf8(read(path, limit)?).map_err(|e| FileError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, e.utf8_error()),
    })
}

/// A folder a command writes, all or nothing: the files go into a
/// temporary sibling (`.NAME.tmp-PID`), and [`OutputDir::commit`] puts it
/// in place of `NAME` at the end, replacing an earlier one whole. A command
/// that fails before committing leaves `NAME` as it was (the temporary
/// folder is removed when the value is dropped), so a folder never mixes
/// the files of two runs.
#[derive(Debug)]
pub struct OutputDir {
    target: PathBuf,
    tmp: PathBuf,
    committed: bool,
}

impl OutputDir {
    /// Start writing the folder `target` (its parents are made). If it
    /// exists it must be a folder holding nothing but files named in
    /// `owned` (an earlier run's outputs): replacing it must never delete
    /// anything else, such as the input a mistyped `--out` names.
    pub fn create(target: &Path, owned: &[&str]) -> Result<OutputDir, FileError> {
        OutputDir::create_owning(target, &|name| owned.contains(&name))
    }

    /// [`OutputDir::create`] for a folder whose files are named by a rule
    /// (`explain_00042.png`): an existing `target` may hold only files
    /// whose names `owns` accepts.
    pub fn create_owning(
        target: &Path,
        owns: &dyn Fn(&str) -> bool,
    ) -> Result<OutputDir, FileError> {
        let io = |source| FileError::Io {
            path: target.to_path_buf(),
            source,
        };
        if let Ok(meta) = std::fs::metadata(target) {
            if !meta.is_dir() {
                return Err(FileError::NotRegular {
                    path: target.to_path_buf(),
                    kind: "not a folder",
                });
            }
            for entry in std::fs::read_dir(target).map_err(io)? {
                let name = entry.map_err(io)?.file_name();
                if !name.to_str().is_some_and(owns) {
                    return Err(FileError::Foreign {
                        path: target.to_path_buf(),
                        name: name.to_string_lossy().into_owned(),
                    });
                }
            }
        }
        let name = target.file_name().ok_or_else(|| {
            io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "names no folder",
            ))
        })?;
        let sibling = |what: &str| {
            let mut n = std::ffi::OsString::from(".");
            n.push(name);
            n.push(format!(".{what}-{}", std::process::id()));
            target.with_file_name(n)
        };
        if let Some(parent) = target.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let tmp = sibling("tmp");
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir(&tmp).map_err(io)?;
        Ok(OutputDir {
            target: target.to_path_buf(),
            tmp,
            committed: false,
        })
    }

    /// Where to write the files now.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Put the finished folder in place of the target.
    pub fn commit(mut self) -> Result<(), FileError> {
        let io = |source| FileError::Io {
            path: self.target.clone(),
            source,
        };
        let old = {
            let mut n = self.tmp.file_name().unwrap_or_default().to_os_string();
            n.push(".old");
            self.tmp.with_file_name(n)
        };
        let had = self.target.exists();
        if had {
            std::fs::rename(&self.target, &old).map_err(io)?;
        }
        if let Err(e) = std::fs::rename(&self.tmp, &self.target) {
            if had {
                let _ = std::fs::rename(&old, &self.target);
            }
            return Err(io(e));
        }
        self.committed = true;
        if had {
            let _ = std::fs::remove_dir_all(&old);
        }
        Ok(())
    }
}

impl Drop for OutputDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_by_kind_and_size_before_reading() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("f");
        std::fs::write(&f, b"12345").unwrap();
        assert_eq!(read(&f, 5).unwrap(), b"12345");
        assert!(matches!(
            read(&f, 4),
            Err(FileError::TooLarge {
                bytes: 5,
                limit: 4,
                ..
            })
        ));
        let e = read(dir.path(), 10).unwrap_err();
        assert!(
            e.to_string().contains("not a regular file (a directory)"),
            "{e}"
        );
        // /dev/zero reports no size: refused by kind, never read.
        let e = read(Path::new("/dev/zero"), 10).unwrap_err();
        assert!(e.to_string().contains("a character device"), "{e}");
        // A FIFO with no writer: refused at once instead of blocking in open().
        let fifo = dir.path().join("fifo");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        assert!(made.unwrap().success());
        let e = read(&fifo, 10).unwrap_err();
        assert!(e.to_string().contains("a FIFO"), "{e}");
        // A symbolic link to the FIFO names the FIFO, not "missing".
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(&fifo, &link).unwrap();
        assert!(read(&link, 10).unwrap_err().to_string().contains("a FIFO"));
        assert!(matches!(
            read(&dir.path().join("none"), 10),
            Err(FileError::Io { .. })
        ));
    }

    #[test]
    fn an_output_folder_is_all_or_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("old.txt"), "old").unwrap();
        // A failed run (dropped before commit) leaves the old folder alone.
        {
            let o = OutputDir::create(&out, &["old.txt", "new.txt"]).unwrap();
            std::fs::write(o.path().join("new.txt"), "half").unwrap();
        }
        let names = |d: &Path| {
            let mut v: Vec<String> = std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        assert_eq!(names(&out), ["old.txt"]);
        assert_eq!(names(dir.path()), ["out"], "no temporary folder left");
        // A finished one replaces it whole.
        let o = OutputDir::create(&out, &["old.txt", "new.txt"]).unwrap();
        std::fs::write(o.path().join("new.txt"), "new").unwrap();
        o.commit().unwrap();
        assert_eq!(names(&out), ["new.txt"]);
        assert_eq!(names(dir.path()), ["out"]);
        // A file in the way is refused.
        std::fs::write(dir.path().join("file"), "").unwrap();
        let e = OutputDir::create(&dir.path().join("file"), &[]).unwrap_err();
        assert!(e.to_string().contains("not a folder"), "{e}");
        // A folder with anything else in it (an episode, other results) is
        // never replaced.
        std::fs::write(out.join("measurements_00000.json"), "{}").unwrap();
        let e = OutputDir::create(&out, &["new.txt"]).unwrap_err();
        assert!(e.to_string().contains("\"measurements_00000.json\""), "{e}");
        assert!(out.join("new.txt").exists());
    }
}
