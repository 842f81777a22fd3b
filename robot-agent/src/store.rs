//! The experience store: every pick attempt in SQLite, written before the robot moves and
//! completed after, so a crash loses no record (an attempt left `started` is one the agent
//! did not see end). [`Store::export`] writes it as JSON lines, one attempt a line, for
//! training.
//!
//! An attempt holds the cloud's hash and size (FNV-1a 64 of its point coordinates), the
//! request without the cloud, every grasp returned, the one executed, the outcome and its
//! cause, the plan and execution times, and the faults met on the way, each as JSON.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use grasp_planner::PointCloud;
use grasp_sim::Bin;

use rusqlite::{Connection, params};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::cell::PoseConfig;

/// Why the store failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite failed.
    #[error("experience store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    /// A stored column is not valid JSON.
    #[error("experience store: attempt {id}: {column} is not JSON: {detail}")]
    Json {
        /// The attempt.
        id: i64,
        /// The column.
        column: &'static str,
        /// The parser's message.
        detail: String,
    },
    /// Writing the export failed.
    #[error("export: {0}")]
    Io(#[from] std::io::Error),
    /// An attempt that is not in the store.
    #[error("experience store: no attempt {0}")]
    NoAttempt(i64),
}

/// How an attempt ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Recorded before motion, not (yet) completed.
    Started,
    /// The part was delivered to the drop pose.
    Success,
    /// The grasp failed (nothing held, the part lost): the cell is fine.
    Failed,
    /// A device fault stopped the attempt.
    Fault,
}

impl Outcome {
    fn as_str(self) -> &'static str {
        match self {
            Self::Started => "started",
            Self::Success => "success",
            Self::Failed => "failed",
            Self::Fault => "fault",
        }
    }

    fn parse(text: &str) -> Option<Self> {
        [Self::Started, Self::Success, Self::Failed, Self::Fault]
            .into_iter()
            .find(|o| o.as_str() == text)
    }
}

/// What is known of an attempt before motion starts.
#[derive(Debug, Clone, PartialEq)]
pub struct NewAttempt {
    /// FNV-1a 64 of the cloud's point coordinates, hex.
    pub cloud_hash: String,
    /// Points in the cloud.
    pub cloud_points: usize,
    /// The plan request without its cloud.
    pub request: Value,
    /// Every grasp returned, best first.
    pub grasps: Value,
    /// Index into `grasps` of the one executed (`None`: none could be).
    pub executed: Option<usize>,
    /// Planning time, seconds.
    pub plan_s: f64,
}

/// One attempt as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    /// Row ID, increasing.
    pub id: i64,
    /// When it was recorded, seconds since the Unix epoch.
    pub started_unix_s: f64,
    /// When it was completed; `None` while `started`.
    pub finished_unix_s: Option<f64>,
    /// FNV-1a 64 of the cloud's point coordinates, hex.
    pub cloud_hash: String,
    /// Points in the cloud.
    pub cloud_points: usize,
    /// The plan request without its cloud.
    pub request: Value,
    /// Every grasp returned, best first.
    pub grasps: Value,
    /// Index of the executed grasp.
    pub executed: Option<usize>,
    /// How it ended.
    pub outcome: Outcome,
    /// Why, when it did not succeed.
    pub cause: Option<String>,
    /// Planning time, seconds.
    pub plan_s: f64,
    /// Time from the start of motion to the end of the attempt, seconds.
    pub execute_s: Option<f64>,
    /// Faults met, in order (device and message).
    pub faults: Value,
}

/// The SQLite experience store.
pub struct Store {
    db: Connection,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS attempts (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started_unix_s REAL NOT NULL,
    finished_unix_s REAL,
    cloud_hash TEXT NOT NULL,
    cloud_points INTEGER NOT NULL,
    request TEXT NOT NULL,
    grasps TEXT NOT NULL,
    executed INTEGER,
    outcome TEXT NOT NULL,
    cause TEXT,
    plan_s REAL NOT NULL,
    execute_s REAL,
    faults TEXT NOT NULL DEFAULT '[]'
);";

fn now_unix_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Store {
    /// Opens (creating if needed) the store at `path`.
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let db = Connection::open(path)?;
        // Each write is its own transaction and reaches the disk before the robot moves.
        db.pragma_update(None, "journal_mode", "WAL")?;
        db.pragma_update(None, "synchronous", "FULL")?;
        db.execute_batch(SCHEMA)?;
        Ok(Self { db })
    }

    /// Records an attempt as `started`; returns its ID.
    pub fn begin(&self, attempt: &NewAttempt) -> Result<i64, StoreError> {
        self.db.execute(
            "INSERT INTO attempts (started_unix_s, cloud_hash, cloud_points, request, grasps, \
             executed, outcome, plan_s) VALUES (?1, ?2, ?3, ?4, ?5, ?6, 'started', ?7)",
            params![
                now_unix_s(),
                attempt.cloud_hash,
                attempt.cloud_points as i64,
                attempt.request.to_string(),
                attempt.grasps.to_string(),
                attempt.executed.map(|k| k as i64),
                attempt.plan_s,
            ],
        )?;
        Ok(self.db.last_insert_rowid())
    }

    /// Completes attempt `id`.
    pub fn finish(
        &self,
        id: i64,
        outcome: Outcome,
        cause: Option<&str>,
        execute_s: f64,
        faults: &Value,
    ) -> Result<(), StoreError> {
        let changed = self.db.execute(
            "UPDATE attempts SET finished_unix_s = ?2, outcome = ?3, cause = ?4, execute_s = ?5, \
             faults = ?6 WHERE id = ?1",
            params![
                id,
                now_unix_s(),
                outcome.as_str(),
                cause,
                execute_s,
                faults.to_string()
            ],
        )?;
        if changed == 1 {
            Ok(())
        } else {
            Err(StoreError::NoAttempt(id))
        }
    }

    /// Updates a started attempt's plan: the grasps known now and the one executed (a streamed
    /// plan whose ranking came in while the arm was on its way).
    pub fn replan(
        &self,
        id: i64,
        grasps: &Value,
        executed: Option<usize>,
    ) -> Result<(), StoreError> {
        let changed = self.db.execute(
            "UPDATE attempts SET grasps = ?2, executed = ?3 WHERE id = ?1 AND outcome = 'started'",
            params![id, grasps.to_string(), executed.map(|k| k as i64)],
        )?;
        if changed == 1 {
            Ok(())
        } else {
            Err(StoreError::NoAttempt(id))
        }
    }

    /// Every attempt, oldest first.
    pub fn attempts(&self) -> Result<Vec<Attempt>, StoreError> {
        let mut statement = self.db.prepare(
            "SELECT id, started_unix_s, finished_unix_s, cloud_hash, cloud_points, request, \
             grasps, executed, outcome, cause, plan_s, execute_s, faults FROM attempts ORDER BY id",
        )?;
        let rows = statement.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, f64>(1)?,
                r.get::<_, Option<f64>>(2)?,
                r.get::<_, String>(3)?,
                r.get::<_, i64>(4)?,
                [
                    r.get::<_, String>(5)?,
                    r.get::<_, String>(6)?,
                    r.get::<_, String>(12)?,
                ],
                r.get::<_, Option<i64>>(7)?,
                r.get::<_, String>(8)?,
                r.get::<_, Option<String>>(9)?,
                r.get::<_, f64>(10)?,
                r.get::<_, Option<f64>>(11)?,
            ))
        })?;
        let mut attempts = Vec::new();
        for row in rows {
            let (
                id,
                started,
                finished,
                hash,
                points,
                [request, grasps, faults],
                executed,
                outcome,
                cause,
                plan_s,
                execute_s,
            ) = row?;
            let json = |column: &'static str, text: &str| {
                serde_json::from_str(text).map_err(|e| StoreError::Json {
                    id,
                    column,
                    detail: e.to_string(),
                })
            };
            attempts.push(Attempt {
                id,
                started_unix_s: started,
                finished_unix_s: finished,
                cloud_hash: hash,
                cloud_points: points.max(0) as usize,
                request: json("request", &request)?,
                grasps: json("grasps", &grasps)?,
                executed: executed.map(|k| k.max(0) as usize),
                outcome: Outcome::parse(&outcome).ok_or_else(|| StoreError::Json {
                    id,
                    column: "outcome",
                    detail: format!("unknown outcome {outcome:?}"),
                })?,
                cause,
                plan_s,
                execute_s,
                faults: json("faults", &faults)?,
            });
        }
        Ok(attempts)
    }

    /// One attempt.
    pub fn attempt(&self, id: i64) -> Result<Option<Attempt>, StoreError> {
        Ok(self.attempts()?.into_iter().find(|a| a.id == id))
    }

    /// Writes every attempt as one JSON object a line; returns how many.
    pub fn export(&self, out: &mut dyn Write) -> Result<usize, StoreError> {
        let attempts = self.attempts()?;
        for attempt in &attempts {
            let line = serde_json::to_string(attempt).map_err(|e| StoreError::Json {
                id: attempt.id,
                column: "export",
                detail: e.to_string(),
            })?;
            writeln!(out, "{line}")?;
        }
        Ok(attempts.len())
    }
}

/// A grasp as stored in [`Attempt::grasps`] (written by the pick loop, read for training).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredGrasp {
    /// Its rank in the plan, 1 = best.
    pub rank: u32,
    /// The grasp pose in the robot base frame (`None`: the server's pose did not decode).
    pub base_from_tool: Option<PoseConfig>,
    /// The pre-grasp pose, base frame.
    pub pregrasp: Option<PoseConfig>,
    /// Jaw width at contact, metres.
    pub width_m: f64,
    /// The jaw's opening for the approach, metres.
    pub open_width_m: f64,
    /// The planner's score.
    pub score: f64,
    /// The fit's error.
    pub fitting_error: f64,
}

impl Attempt {
    /// The grasp executed, if the attempt executed one and it is stored whole.
    #[must_use]
    pub fn executed_grasp(&self) -> Option<StoredGrasp> {
        let k = self.executed?;
        serde_json::from_value(self.grasps.get(k)?.clone()).ok()
    }

    /// The bin the plan was asked for, as the request recorded it.
    #[must_use]
    pub fn bin(&self) -> Option<Bin> {
        serde_json::from_value(self.request.get("bin")?.clone()).ok()
    }

    /// The catalogue name of the gripper the plan was asked for (`None`: a gripper file).
    #[must_use]
    pub fn gripper_name(&self) -> Option<&str> {
        self.request.get("gripper")?.get("name")?.as_str()
    }
}

/// Clouds kept beside the store, one binary PLY per planned cloud named by its
/// [`cloud_hash`], so that an attempt can be replayed (and a model trained on it). Only the
/// newest `keep` files stay: a file is 24 bytes a point (5.3 MB for 220k points).
pub struct CloudArchive {
    dir: PathBuf,
    keep: usize,
}

/// Why a kept cloud could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CloudArchiveError {
    /// The file system failed.
    #[error("cloud archive {path}: {source}")]
    Io {
        /// The file or folder.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a readable cloud.
    #[error("cloud archive: {0}")]
    Read(#[from] grasp_client::cloud_file::CloudFileError),
    /// The file holds another cloud than its name says.
    #[error("cloud archive {path}: the cloud in it hashes to {found}")]
    Mismatch {
        /// The file.
        path: String,
        /// Its cloud's hash.
        found: String,
    },
}

impl CloudArchive {
    /// The archive in `dir` (created if missing) keeping the newest `keep` clouds.
    pub fn open(dir: &Path, keep: usize) -> Result<Self, CloudArchiveError> {
        std::fs::create_dir_all(dir).map_err(|source| CloudArchiveError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        Ok(Self {
            dir: dir.to_owned(),
            keep: keep.max(1),
        })
    }

    /// Where the cloud of hash `hash` is kept in `dir`.
    #[must_use]
    pub fn path_of(dir: &Path, hash: &str) -> PathBuf {
        dir.join(format!("{hash}.ply"))
    }

    /// Writes `cloud` (beside its final name, then renamed, so a reader never sees half a
    /// file) unless it is there already, then drops the oldest files over the limit.
    pub fn keep(&self, cloud: &PointCloud) -> Result<PathBuf, CloudArchiveError> {
        let path = Self::path_of(&self.dir, &cloud_hash(cloud));
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| CloudArchiveError::Io { path, source }
        };
        if !path.exists() {
            let tmp = path.with_extension("ply.tmp");
            grasp_client::cloud_file::write_ply(&tmp, cloud).map_err(io(&tmp))?;
            std::fs::rename(&tmp, &path).map_err(io(&path))?;
        }
        let mut kept: Vec<(SystemTime, PathBuf)> = std::fs::read_dir(&self.dir)
            .map_err(io(&self.dir))?
            .filter_map(Result::ok)
            .filter(|e| e.path().extension().is_some_and(|x| x == "ply"))
            .filter_map(|e| Some((e.metadata().ok()?.modified().ok()?, e.path())))
            .collect();
        if kept.len() > self.keep {
            kept.sort();
            for (_, old) in &kept[..kept.len() - self.keep] {
                if *old != path {
                    std::fs::remove_file(old).map_err(io(old))?;
                }
            }
        }
        Ok(path)
    }

    /// The cloud of hash `hash` kept in `dir`, checked against its hash.
    pub fn read(dir: &Path, hash: &str) -> Result<PointCloud, CloudArchiveError> {
        let path = Self::path_of(dir, hash);
        let cloud = grasp_client::cloud_file::read_cloud(&path)?;
        let found = cloud_hash(&cloud);
        if found != hash {
            return Err(CloudArchiveError::Mismatch {
                path: path.display().to_string(),
                found,
            });
        }
        Ok(cloud)
    }
}

/// FNV-1a 64 of a cloud's point coordinates (their f32 bytes, little-endian), hex.
#[must_use]
pub fn cloud_hash(cloud: &PointCloud) -> String {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for p in cloud.points() {
        for c in [p.x, p.y, p.z] {
            for b in c.to_le_bytes() {
                hash ^= u64::from(b);
                hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
    }
    format!("{hash:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_store(name: &str) -> (Store, std::path::PathBuf) {
        let path = std::env::temp_dir().join(format!(
            "grasp-agent-store-{}-{name}.sqlite",
            std::process::id()
        ));
        let _ = std::fs::remove_file(&path);
        (Store::open(&path).unwrap(), path)
    }

    #[test]
    fn an_attempt_is_written_before_and_completed_after_and_exported() {
        let (store, path) = temp_store("roundtrip");
        let attempt = NewAttempt {
            cloud_hash: "00ff".into(),
            cloud_points: 3,
            request: serde_json::json!({"seed": 1}),
            grasps: serde_json::json!([{"rank": 1}]),
            executed: Some(0),
            plan_s: 0.25,
        };
        let id = store.begin(&attempt).unwrap();
        // Reopened, as after a crash: the attempt is there, started.
        drop(store);
        let store = Store::open(&path).unwrap();
        let started = store.attempt(id).unwrap().unwrap();
        assert_eq!(started.outcome, Outcome::Started);
        assert_eq!(started.finished_unix_s, None);
        assert_eq!(started.request, attempt.request);

        let faults = serde_json::json!([{"device": "gripper", "message": "timeout"}]);
        store
            .finish(id, Outcome::Fault, Some("gripper timeout"), 1.5, &faults)
            .unwrap();
        assert!(
            store
                .finish(id + 1, Outcome::Success, None, 0.0, &faults)
                .is_err()
        );
        let mut out = Vec::new();
        assert_eq!(store.export(&mut out).unwrap(), 1);
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 1);
        let back: Attempt = serde_json::from_str(lines[0]).unwrap();
        assert_eq!(back.outcome, Outcome::Fault);
        assert_eq!(back.cause.as_deref(), Some("gripper timeout"));
        assert_eq!(back.faults, faults);
        assert_eq!(back.executed, Some(0));
        drop(store);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn the_cloud_hash_changes_with_any_coordinate() {
        let a = grasp_planner::PointCloud::new(vec![nalgebra::Point3::new(0.1, 0.2, 0.3)]).unwrap();
        let b =
            grasp_planner::PointCloud::new(vec![nalgebra::Point3::new(0.1, 0.2, 0.30001)]).unwrap();
        assert_eq!(cloud_hash(&a), cloud_hash(&a.clone()));
        assert_ne!(cloud_hash(&a), cloud_hash(&b));
        assert_eq!(cloud_hash(&a).len(), 16);
    }

    #[test]
    fn kept_clouds_read_back_by_hash_and_only_the_newest_stay() {
        let dir = std::env::temp_dir().join(format!("grasp-agent-archive-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let archive = CloudArchive::open(&dir, 2).unwrap();
        let clouds: Vec<PointCloud> = (0..3)
            .map(|k| {
                let x = k as f32 * 0.01;
                PointCloud::new(vec![
                    nalgebra::Point3::new(x, 0.0, 0.0),
                    nalgebra::Point3::new(x, 0.5, 0.25),
                ])
                .unwrap()
            })
            .collect();
        let mut paths = Vec::new();
        for cloud in &clouds {
            paths.push(archive.keep(cloud).unwrap());
            // Distinct modification times, oldest first.
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        assert!(
            !paths[0].exists(),
            "the oldest cloud is dropped over the limit"
        );
        for cloud in &clouds[1..] {
            let back = CloudArchive::read(&dir, &cloud_hash(cloud)).unwrap();
            assert_eq!(back.points(), cloud.points());
        }
        // A file whose cloud is not the one its name says is refused.
        std::fs::copy(&paths[1], CloudArchive::path_of(&dir, "0000000000000000")).unwrap();
        assert!(matches!(
            CloudArchive::read(&dir, "0000000000000000"),
            Err(CloudArchiveError::Mismatch { .. })
        ));
        assert!(CloudArchive::read(&dir, "ffffffffffffffff").is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
