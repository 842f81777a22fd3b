//! Models per gripper from a directory (`NAME.onnx` for the gripper `NAME`), reloaded when a
//! file is replaced.
//!
//! [`ModelRegistry::refresh`] looks at the directory again: a new or replaced file (its size,
//! modification time or inode changed, as an atomic rename does) is loaded and, once it has
//! loaded, takes over from the previous model; a file that fails to load is reported and the
//! previous model keeps serving; a removed file drops its model. Calls that already hold a
//! model finish on it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::SystemTime;

use crate::model::{Model, ModelError};

/// The file name suffix of a model.
pub const EXTENSION: &str = "onnx";

/// What identifies a version of a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    len: u64,
    modified: Option<SystemTime>,
    inode: u64,
}

impl Stamp {
    fn of(meta: &std::fs::Metadata) -> Self {
        #[cfg(unix)]
        let inode = std::os::unix::fs::MetadataExt::ino(meta);
        #[cfg(not(unix))]
        let inode = 0;
        Self {
            len: meta.len(),
            modified: meta.modified().ok(),
            inode,
        }
    }
}

#[derive(Debug)]
struct Entry {
    model: Option<Arc<Model>>,
    /// The version of the file last tried (loaded or refused).
    stamp: Stamp,
}

/// What a refresh changed.
#[derive(Debug, Default)]
pub struct Refresh {
    /// Grippers whose model was loaded (new or replaced).
    pub loaded: Vec<String>,
    /// Grippers whose model file was removed.
    pub removed: Vec<String>,
    /// Files that failed to load (any previous model of that gripper keeps serving).
    pub failed: Vec<(PathBuf, ModelError)>,
}

/// The models of a directory, by gripper name.
#[derive(Debug)]
pub struct ModelRegistry {
    dir: PathBuf,
    entries: RwLock<BTreeMap<String, Entry>>,
}

impl ModelRegistry {
    /// A registry over `dir`, loaded once ([`ModelRegistry::refresh`]); an unreadable
    /// directory is an error, a file that fails to load is in the returned report.
    pub fn open(dir: &Path) -> Result<(Self, Refresh), ModelError> {
        let registry = Self {
            dir: dir.to_owned(),
            entries: RwLock::new(BTreeMap::new()),
        };
        let report = registry.refresh()?;
        Ok((registry, report))
    }

    /// The directory.
    #[must_use]
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The model for `gripper`, if one is loaded.
    #[must_use]
    pub fn get(&self, gripper: &str) -> Option<Arc<Model>> {
        self.read().get(gripper).and_then(|e| e.model.clone())
    }

    /// The grippers that have a model.
    #[must_use]
    pub fn grippers(&self) -> Vec<String> {
        self.read()
            .iter()
            .filter(|(_, e)| e.model.is_some())
            .map(|(name, _)| name.clone())
            .collect()
    }

    /// Looks at the directory again, as the module's docs say.
    pub fn refresh(&self) -> Result<Refresh, ModelError> {
        let read_error = |e: std::io::Error| ModelError::Read {
            path: self.dir.display().to_string(),
            reason: e.to_string(),
        };
        let mut found: BTreeMap<String, (PathBuf, Stamp)> = BTreeMap::new();
        for entry in std::fs::read_dir(&self.dir).map_err(read_error)? {
            let Ok(entry) = entry else { continue };
            let path = entry.path();
            if path.extension().and_then(|e| e.to_str()) != Some(EXTENSION) {
                continue;
            }
            let (Some(name), Ok(meta)) = (
                path.file_stem().and_then(|s| s.to_str()).map(str::to_owned),
                std::fs::metadata(&path),
            ) else {
                continue;
            };
            if meta.is_file() {
                found.insert(name, (path, Stamp::of(&meta)));
            }
        }
        let mut report = Refresh::default();
        // Load outside the lock: a call in flight is never held up by a load.
        let stale: Vec<(String, PathBuf, Stamp)> = {
            let entries = self.read();
            found
                .iter()
                .filter(|(name, (_, stamp))| entries.get(*name).is_none_or(|e| e.stamp != *stamp))
                .map(|(name, (path, stamp))| (name.clone(), path.clone(), *stamp))
                .collect()
        };
        let mut loads = Vec::new();
        for (name, path, stamp) in stale {
            let loaded = Model::load(&path).and_then(|m| {
                if m.info().gripper == name {
                    Ok(m)
                } else {
                    Err(ModelError::WrongGripper {
                        file: name.clone(),
                        trained_for: m.info().gripper.clone(),
                    })
                }
            });
            loads.push((name, path, stamp, loaded));
        }
        let mut entries = self
            .entries
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        for (name, path, stamp, loaded) in loads {
            match loaded {
                Ok(model) => {
                    entries.insert(
                        name.clone(),
                        Entry {
                            model: Some(Arc::new(model)),
                            stamp,
                        },
                    );
                    report.loaded.push(name);
                }
                Err(e) => {
                    let entry = entries.entry(name).or_insert(Entry { model: None, stamp });
                    entry.stamp = stamp;
                    report.failed.push((path, e));
                }
            }
        }
        let gone: Vec<String> = entries
            .keys()
            .filter(|name| !found.contains_key(*name))
            .cloned()
            .collect();
        for name in gone {
            if entries.remove(&name).is_some_and(|e| e.model.is_some()) {
                report.removed.push(name);
            }
        }
        Ok(report)
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<String, Entry>> {
        self.entries
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}
