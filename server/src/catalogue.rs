//! The server's gripper catalogue: the planner's built-ins plus any TOML files in
//! `--grippers-dir`, validated once at start-up and shared by every call.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use grasp_planner::{Gripper, catalogue};

/// Name of the gripper used when a client does not choose.
pub const DEFAULT_GRIPPER: &str = "default";

/// Grippers by name (a `BTreeMap`, so listings come out sorted).
#[derive(Debug, Clone)]
pub struct Catalogue {
    grippers: BTreeMap<String, Arc<Gripper>>,
}

impl Catalogue {
    /// The built-ins, then every `*.toml` in `dir` (a file may not reuse a name).
    pub fn load(dir: Option<&Path>) -> anyhow::Result<Self> {
        let mut grippers = BTreeMap::new();
        for name in catalogue::BUILTIN_NAMES {
            let g = catalogue::builtin(name)
                .with_context(|| format!("built-in gripper {name} is invalid"))?;
            grippers.insert(name.to_owned(), Arc::new(g));
        }
        if let Some(dir) = dir {
            let mut paths: Vec<_> = std::fs::read_dir(dir)
                .with_context(|| format!("reading grippers directory {}", dir.display()))?
                .filter_map(Result::ok)
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "toml"))
                .collect();
            paths.sort();
            for path in paths {
                let text = std::fs::read_to_string(&path)
                    .with_context(|| format!("reading {}", path.display()))?;
                let g = Gripper::from_toml(&text)
                    .with_context(|| format!("gripper file {}", path.display()))?;
                anyhow::ensure!(
                    !grippers.contains_key(g.name()),
                    "gripper file {} reuses the name {:?}",
                    path.display(),
                    g.name()
                );
                grippers.insert(g.name().to_owned(), Arc::new(g));
            }
        }
        Ok(Self { grippers })
    }

    /// A gripper by name.
    #[must_use]
    pub fn get(&self, name: &str) -> Option<Arc<Gripper>> {
        self.grippers.get(name).cloned()
    }

    /// All grippers, sorted by name.
    pub fn iter(&self) -> impl Iterator<Item = &Gripper> {
        self.grippers.values().map(AsRef::as_ref)
    }

    /// The names, comma-separated, for messages.
    #[must_use]
    pub fn names(&self) -> String {
        self.grippers
            .keys()
            .map(String::as_str)
            .collect::<Vec<_>>()
            .join(", ")
    }
}
