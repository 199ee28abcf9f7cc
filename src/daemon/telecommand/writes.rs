//! The writes telecommands ask for (`protocols/icd-output.md` §5.2): `CHECKPOINT_NOW` and the
//! backup of `RESET_MODEL`, run one at a time on a blocking thread, never awaited on the event
//! loop. The loop takes a [`Snapshot`] (a copy of the node statistics, not a clone of the
//! model), starts the write and goes on; it collects the outcome in its own `select!` arm and
//! only then acknowledges, so an acknowledgement still says whether the file was written.
//!
//! Requests queue in order; a request of the same kind as the last one queued and not yet
//! started joins it, and every command a write covers is acknowledged by its outcome. A write
//! never overlaps the periodic checkpoint: the loop starts one only while the other is idle.
//!
//! A reset replaces the model only once its backup is on disk: learning is held while the
//! backup is written (so nothing learned after the snapshot would be thrown away; a FREEZE,
//! UNFREEZE or signal meanwhile sets the state learning returns to), and if the model learned
//! anyway the backup is taken again first.
//! Backups are `<checkpoint.path>.before-reset-<unix seconds>-<n>`, created exclusively.

use crate::config::settings::Settings;
use crate::daemon::model::{fresh_model, phase_model};
use crate::daemon::sigma_tuner::SigmaTuner;
use crate::estimators::checkpoint::{self, CheckpointError, Snapshot};
use crate::estimators::grnn::online::refresh_status::RefreshLimit;
use crate::estimators::grnn::online::OnlineGrnn;
use crate::estimators::phase::PhaseModel;
use std::collections::VecDeque;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};
use stu_protocols::telecommand::{TcHeader, TcReason};
use tokio::task::JoinHandle;

/// A command waiting for the outcome of a write, to be acknowledged by it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Waiter {
    pub from: SocketAddr,
    pub header: TcHeader,
    pub code: u8,
}

/// What a write is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Checkpoint,
    Reset,
}

impl Kind {
    pub(super) fn name(self) -> &'static str {
        match self {
            Self::Checkpoint => "CHECKPOINT_NOW",
            Self::Reset => "RESET_MODEL",
        }
    }
}

/// A fresh model, S-curve term and tuner for a reset, made beside its backup.
pub(in crate::daemon) struct Fresh {
    pub(super) model: OnlineGrnn,
    pub(super) phase: Option<PhaseModel>,
    pub(super) tuner: SigmaTuner,
}

/// What a finished write reports: the file written, and for a reset what replaces the model.
type Outcome = Result<(PathBuf, Option<Box<Fresh>>), String>;

struct Running {
    kind: Kind,
    waiters: Vec<Waiter>,
    /// Samples learned in the model the snapshot was taken of.
    samples: u64,
    /// For a reset: the frozen state learning returns to (or the fresh model takes).
    frozen: bool,
    job: JoinHandle<Outcome>,
}

/// The queue and the write in flight (module docs).
#[derive(Default)]
pub(in crate::daemon) struct Writes {
    queue: VecDeque<(Kind, Vec<Waiter>)>,
    running: Option<Running>,
}

/// What [`Writes::next`] has for the loop.
pub(in crate::daemon) enum WriteEvent {
    /// A request is queued and nothing is being written: start it.
    Start,
    /// The write in flight finished.
    Finished(Outcome),
}

/// A write the loop started: what it acknowledges once the write is over.
pub(super) struct Done {
    pub kind: Kind,
    pub waiters: Vec<Waiter>,
    pub result: Result<(), TcReason>,
}

impl Writes {
    /// Whether a write is in flight (the periodic checkpoint waits for it).
    pub(in crate::daemon) fn busy(&self) -> bool {
        self.running.is_some()
    }

    /// Queue a request, joining the last one queued when of the same kind (then `true`).
    pub(super) fn request(&mut self, kind: Kind, waiter: Waiter) -> bool {
        match self.queue.back_mut() {
            Some((k, waiters)) if *k == kind => {
                waiters.push(waiter);
                true
            }
            _ => {
                self.queue.push_back((kind, vec![waiter]));
                false
            }
        }
    }

    /// Freeze or unfreeze learning (a telecommand or a signal): the model's state, or while a
    /// reset holds learning, the state it gives back (or the fresh model takes). Whether it was
    /// held.
    pub(in crate::daemon) fn set_frozen(&mut self, model: &mut OnlineGrnn, frozen: bool) -> bool {
        match self.running.as_mut().filter(|r| r.kind == Kind::Reset) {
            Some(running) => {
                running.frozen = frozen;
                true
            }
            None => {
                model.set_frozen(frozen);
                false
            }
        }
    }

    /// The next thing to do: collect the write in flight, or start the next request; pending
    /// while there is neither. Cancel-safe (the job handle stays in place).
    pub(in crate::daemon) async fn next(&mut self) -> WriteEvent {
        if let Some(running) = &mut self.running {
            let outcome = match (&mut running.job).await {
                Ok(outcome) => outcome,
                Err(e) => Err(format!("write task failed: {e}")),
            };
            return WriteEvent::Finished(outcome);
        }
        if self.queue.is_empty() {
            std::future::pending::<()>().await;
        }
        WriteEvent::Start
    }

    /// Start the request at the head of the queue from `model` and `sections` as they are now.
    /// A reset holds learning until its backup is written.
    pub(super) fn start(
        &mut self,
        model: &mut OnlineGrnn,
        sections: Vec<checkpoint::Section>,
        settings: &Settings,
        sigma_mode: crate::config::model::SigmaMode,
    ) -> Result<(), Done> {
        let Some((kind, waiters)) = self.queue.pop_front() else {
            return Ok(());
        };
        let Some(path) = settings.checkpoint.clone() else {
            return Err(Done {
                kind,
                waiters,
                result: Err(TcReason::NoCheckpoint),
            });
        };
        let frozen = model.is_frozen();
        let limit = model.refresh_limit().clone();
        let snapshot = Snapshot::of(model, sections);
        let samples = snapshot.samples_learned();
        let job = match kind {
            Kind::Checkpoint => tokio::task::spawn_blocking(move || {
                checkpoint::save_snapshot(&path, &snapshot)
                    .map(|()| (path, None))
                    .map_err(|e| e.to_string())
            }),
            Kind::Reset => {
                model.set_frozen(true);
                let settings = settings.clone();
                tokio::task::spawn_blocking(move || {
                    let backup = checkpoint::save_new(&backup_base(&path), &snapshot)
                        .map_err(|e: CheckpointError| e.to_string())?;
                    let fresh = fresh(&settings, sigma_mode, limit)
                        .map_err(|e| format!("{} written, but {e}", backup.display()))?;
                    Ok((backup, Some(Box::new(fresh))))
                })
            }
        };
        self.running = Some(Running {
            kind,
            waiters,
            samples,
            frozen,
            job,
        });
        Ok(())
    }

    /// Take the finished write's outcome (after [`WriteEvent::Finished`]). A reset's fresh
    /// model is put in place here, unless the model learned since the snapshot: then the reset
    /// is queued again at the head and nothing is acknowledged yet.
    pub(super) fn finish(
        &mut self,
        outcome: Outcome,
        pipeline: &mut crate::pipeline::Pipeline,
        tuner: &mut SigmaTuner,
    ) -> Option<Done> {
        let running = self.running.take()?;
        let model = pipeline.model_mut();
        let result = match (running.kind, outcome) {
            (_, Err(e)) => {
                tracing::error!("{} failed: {e}", running.kind.name());
                if running.kind == Kind::Reset {
                    model.set_frozen(running.frozen);
                    tracing::error!("model not reset: nothing changed");
                }
                Err(TcReason::ExecutionFailed)
            }
            (Kind::Checkpoint, Ok((path, _))) => {
                tracing::info!(
                    "checkpoint written to {} (telecommand, {} samples learned)",
                    path.display(),
                    running.samples
                );
                Ok(())
            }
            (Kind::Reset, Ok((backup, fresh))) => {
                if model.samples_learned() != running.samples {
                    tracing::warn!(
                        "reset: the model learned while its backup {} was written; backing it up again first",
                        backup.display()
                    );
                    model.set_frozen(running.frozen);
                    self.queue.push_front((Kind::Reset, running.waiters));
                    return None;
                }
                match fresh {
                    Some(mut fresh) => {
                        fresh.model.set_frozen(running.frozen);
                        *pipeline.model_mut() = fresh.model;
                        pipeline.set_phase(fresh.phase);
                        *tuner = fresh.tuner;
                        tracing::warn!(
                            "model reset (telecommand): {} samples learned kept in {}",
                            running.samples,
                            backup.display()
                        );
                        Ok(())
                    }
                    None => {
                        tracing::error!("reset: no fresh model came with the backup; not reset");
                        model.set_frozen(running.frozen);
                        Err(TcReason::ExecutionFailed)
                    }
                }
            }
        };
        Some(Done {
            kind: running.kind,
            waiters: running.waiters,
            result,
        })
    }

    /// At shutdown: the requests not started, taken out to be refused (the final checkpoint
    /// follows).
    pub(super) fn drain_queued(&mut self) -> Vec<(Kind, Vec<Waiter>)> {
        self.queue.drain(..).collect()
    }
}

/// The name a reset's backup starts with: `PATH.before-reset-<unix seconds>` (then `-<n>`).
fn backup_base(path: &Path) -> PathBuf {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut name = path.as_os_str().to_os_string();
    name.push(format!("{}{secs}", checkpoint::BACKUP_INFIX));
    PathBuf::from(name)
}

/// A model that has learned nothing, its S-curve term and a tuner in `sigma_mode` (kept across
/// a reset), bounded by the daemon's `limit` (its cancellation flag and job budget).
fn fresh(
    settings: &Settings,
    sigma_mode: crate::config::model::SigmaMode,
    limit: RefreshLimit,
) -> Result<Fresh, String> {
    let mut tuner = SigmaTuner::new(settings, 0.0);
    tuner.mode = sigma_mode;
    tuner.set_limit(limit);
    let mut model = fresh_model(settings, &tuner)
        .map_err(|e| format!("a fresh model could not be made: {e}"))?;
    model.set_gauge(settings.gauge);
    let phase = phase_model(settings)
        .map_err(|e| format!("a fresh S-curve term could not be made: {e}"))?;
    tuner.floor_px = settings.model_file.sigma_floor_steps * model.grid_step_px();
    Ok(Fresh {
        model,
        phase,
        tuner,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::interface::Sample;
    use crate::measurement::catalog::Catalog;
    use crate::pipeline::{LearningSource, Pipeline, PipelineSettings};
    use std::sync::Arc;

    fn waiter(seq_count: u16) -> Waiter {
        Waiter {
            from: SocketAddr::from(([127, 0, 0, 1], 9)),
            header: TcHeader {
                apid: 0x180,
                seq_count,
            },
            code: 3,
        }
    }

    fn sample(i: u32) -> Sample {
        Sample {
            x_meas_px: f64::from(i % 41) * 12.0 - 240.0,
            y_meas_px: f64::from(i % 37) * 13.0 - 240.0,
            covariates: Default::default(),
            error_px: [0.01, -0.02],
        }
    }

    /// A live daemon's settings with its checkpoint in `dir`, and a pipeline whose model has
    /// learned 300 samples.
    fn bench(dir: &Path) -> (Settings, Pipeline, SigmaTuner) {
        let text = format!(
            "[input]\ndevice = \"x\"\n[checkpoint]\npath = \"{}\"\n",
            dir.join("m.ckpt").display()
        );
        let settings = crate::config::ConfigFile::parse(Path::new("c.toml"), &text)
            .unwrap()
            .validate()
            .unwrap();
        let mut model = OnlineGrnn::new(settings.model, 20.0).unwrap();
        (0..300).for_each(|i| {
            model.learn(&sample(i));
        });
        let pipeline_settings = PipelineSettings::from(&settings);
        let catalog = Arc::new(Catalog::hipparcos().unwrap());
        let pipeline = Pipeline::new(catalog, pipeline_settings, model, LearningSource::External);
        let tuner = SigmaTuner::new(&settings, 0.0);
        (settings, pipeline, tuner)
    }

    /// Start the head of the queue and wait for its outcome.
    async fn run_one(
        writes: &mut Writes,
        settings: &Settings,
        pipeline: &mut Pipeline,
        tuner: &mut SigmaTuner,
        during: impl FnOnce(&mut Pipeline),
    ) -> Option<Done> {
        assert!(matches!(writes.next().await, WriteEvent::Start));
        let started = writes.start(pipeline.model_mut(), Vec::new(), settings, tuner.mode);
        assert!(started.is_ok());
        during(pipeline);
        match writes.next().await {
            WriteEvent::Finished(outcome) => writes.finish(outcome, pipeline, tuner),
            WriteEvent::Start => panic!("nothing was running"),
        }
    }

    fn backups(dir: &Path) -> Vec<PathBuf> {
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.to_string_lossy().contains(".before-reset-"))
            .collect();
        found.sort();
        found
    }

    fn samples_in(path: &Path) -> u64 {
        checkpoint::decode(path, &std::fs::read(path).unwrap())
            .unwrap()
            .samples_learned()
    }

    #[test]
    fn requests_of_a_kind_queued_together_are_served_by_one_write_in_order() {
        let mut writes = Writes::default();
        assert!(!writes.request(Kind::Checkpoint, waiter(1)));
        assert!(writes.request(Kind::Checkpoint, waiter(2)));
        assert!(!writes.request(Kind::Reset, waiter(3)));
        assert!(!writes.request(Kind::Checkpoint, waiter(4)));
        let queued: Vec<(Kind, Vec<u16>)> = writes
            .drain_queued()
            .into_iter()
            .map(|(k, w)| (k, w.iter().map(|w| w.header.seq_count).collect()))
            .collect();
        assert_eq!(
            queued,
            [
                (Kind::Checkpoint, vec![1, 2]),
                (Kind::Reset, vec![3]),
                (Kind::Checkpoint, vec![4])
            ]
        );
    }

    #[test]
    fn a_reset_replaces_the_model_only_once_a_backup_holds_everything_it_learned() {
        let dir = std::env::temp_dir().join(format!("stu-tc-writes-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (settings, mut pipeline, mut tuner) = bench(&dir);
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        runtime.block_on(async {
            let mut writes = Writes::default();
            // Learning held during the backup: the model is frozen until it is written.
            writes.request(Kind::Reset, waiter(1));
            let done = run_one(&mut writes, &settings, &mut pipeline, &mut tuner, |p| {
                assert!(p.model().is_frozen());
            })
            .await
            .expect("done");
            assert_eq!(done.result, Ok(()));
            assert_eq!(pipeline.model().samples_learned(), 0);
            assert!(!pipeline.model().is_frozen());
            let first = backups(&dir);
            assert_eq!(first.len(), 1);
            assert_eq!(samples_in(&first[0]), 300);

            // Were the model to learn while its backup is written (learning resumed by a path
            // that bypasses the hold): not replaced, backed up again first, then reset.
            (0..50).for_each(|i| {
                pipeline.model_mut().learn(&sample(i));
            });
            writes.request(Kind::Reset, waiter(2));
            let again = run_one(&mut writes, &settings, &mut pipeline, &mut tuner, |p| {
                p.model_mut().set_frozen(false);
                p.model_mut().learn(&sample(7));
            })
            .await;
            assert!(again.is_none());
            assert_eq!(pipeline.model().samples_learned(), 51);
            let done = run_one(&mut writes, &settings, &mut pipeline, &mut tuner, |_| {})
                .await
                .expect("done");
            assert_eq!(done.result, Ok(()));
            assert_eq!(done.waiters.len(), 1);
            let all = backups(&dir);
            assert_eq!(all.len(), 3, "{all:?}");
            assert!(all.iter().any(|b| samples_in(b) == 51), "{all:?}");
            assert_eq!(pipeline.model().samples_learned(), 0);
        });
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_backup_that_cannot_be_written_leaves_the_model_and_fails_the_command() {
        let dir = std::env::temp_dir().join(format!("stu-tc-writes-ro-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let (mut settings, mut pipeline, mut tuner) = bench(&dir);
        // A checkpoint path in a directory that does not exist: the backup cannot be created.
        settings.checkpoint = Some(dir.join("missing").join("m.ckpt"));
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        runtime.block_on(async {
            let mut writes = Writes::default();
            writes.request(Kind::Reset, waiter(1));
            let done = run_one(&mut writes, &settings, &mut pipeline, &mut tuner, |_| {})
                .await
                .expect("done");
            assert_eq!(done.result, Err(TcReason::ExecutionFailed));
            assert_eq!(pipeline.model().samples_learned(), 300);
            assert!(!pipeline.model().is_frozen());
        });
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
