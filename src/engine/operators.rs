//! Stages as timely operators. Sources produce a bounded number of batches per activation and
//! reschedule themselves, so a long drive never sits in memory whole; sinks write batches as
//! they arrive and commit a drive when the input frontier passes its timestamp.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, StringArray, UInt64Array};
use arrow::record_batch::RecordBatch;
use timely::dataflow::StreamVec;
use timely::dataflow::channels::pact::Pipeline;
use timely::dataflow::operators::generic::Operator;
use timely::dataflow::operators::{Capability, InputCapability};

use super::{Issue, Item};
use crate::drive::{self, DriveTask};
use crate::schema::quarantine_schema;
use crate::sinks::parquet::{DriveWriter, Layout};
use crate::stages::can_decode::{CanDecodeSpec, CanDecoder};

/// Batches a source emits per activation before yielding to downstream operators.
const BATCHES_PER_ACTIVATION: usize = 4;

/// One file of a drive being read by a source stage.
pub trait FileSource {
    /// The next batch of rows; `None` at the end of the file (or at a fault it reports in
    /// [`FileSource::finish`]).
    fn next_batch(&mut self) -> Option<RecordBatch>;
    /// Statistics and issues of the file, once it is done.
    fn finish(self: Box<Self>, drive: &Arc<str>, stage: &str) -> Vec<Item>;
}

/// Opens a file for a source stage, or says why it cannot be read (a quarantine row).
pub type Opener = Box<dyn Fn(&Path) -> Result<Box<dyn FileSource>, (&'static str, String)>>;

/// Puts a drive's files (found in name order) in the order a source reads them.
pub type Order = Box<dyn Fn(&mut Vec<PathBuf>)>;

struct DriveRead {
    cap: Capability<u64>,
    drive: Arc<str>,
    files: VecDeque<PathBuf>,
    current: Option<Box<dyn FileSource>>,
}

/// Builds a quarantine item.
pub fn issue(
    drive: &Arc<str>,
    file: Option<&Path>,
    stage: &str,
    reason: &str,
    message: String,
    bad_lines: Option<u64>,
) -> Item {
    Item::Issue(Arc::new(Issue {
        drive: drive.to_string(),
        file: file.map(|p| p.display().to_string()),
        stage: stage.to_string(),
        reason: reason.to_string(),
        message,
        bad_lines,
    }))
}

/// A source stage as an operator over the drives routed to this worker: the drive's files
/// matching `globs`, in name order or the order `order` puts them in, each read batch by batch. At most
/// `BATCHES_PER_ACTIVATION` batches leave per activation before the operator reschedules
/// itself, so downstream operators drain them first and memory stays bounded.
pub fn source<'s>(
    drives: StreamVec<'s, u64, DriveTask>,
    id: &str,
    what: &'static str,
    globs: &[String],
    open: Opener,
    order: Option<Order>,
) -> StreamVec<'s, u64, Item> {
    let stage = id.to_string();
    let globs = drive::globset(globs).expect("validated globs");
    let scope = drives.scope();
    drives.unary_frontier(Pipeline, &format!("source:{id}"), move |_cap, info| {
        let activator = scope.activator_for(info.address.clone());
        let mut pending: VecDeque<DriveRead> = VecDeque::new();
        move |(input, _frontier), output| {
            input.for_each(|cap, data| {
                for task in data.drain(..) {
                    let cap = cap.delayed(&task.seq, output.output_index());
                    let drive: Arc<str> = task.id.as_str().into();
                    let files = match drive::files(&task.dir, &globs) {
                        Ok(mut f) => {
                            if let Some(order) = &order {
                                order(&mut f);
                            }
                            f
                        }
                        Err(e) => {
                            output.session(&cap).give(issue(
                                &drive,
                                Some(&task.dir),
                                &stage,
                                "io_error",
                                e.to_string(),
                                None,
                            ));
                            Vec::new()
                        }
                    };
                    if files.is_empty() {
                        let why = format!("no {what} matches the stage's globs");
                        output.session(&cap).give(issue(
                            &drive,
                            Some(&task.dir),
                            &stage,
                            &format!("no_{what}_files"),
                            why,
                            None,
                        ));
                    }
                    // An empty batch first: every table downstream learns of the drive even if
                    // it gets no rows, so a rerun replaces (removes) its old partition.
                    let marker = RecordBatch::new_empty(Arc::new(arrow::datatypes::Schema::empty()));
                    output.session(&cap).give(Item::Batch { drive: drive.clone(), port: 0, batch: marker });
                    pending.push_back(DriveRead { cap, drive, files: files.into(), current: None });
                }
            });
            let mut budget = BATCHES_PER_ACTIVATION;
            while budget > 0 {
                let Some(cur) = pending.front_mut() else { break };
                if cur.current.is_none() {
                    let Some(path) = cur.files.pop_front() else {
                        pending.pop_front();
                        continue;
                    };
                    match open(&path) {
                        Ok(r) => cur.current = Some(r),
                        Err((code, message)) => {
                            output.session(&cur.cap).give(issue(&cur.drive, Some(&path), &stage, code, message, None));
                            continue;
                        }
                    }
                }
                match cur.current.as_mut().expect("open file").next_batch() {
                    Some(batch) => {
                        output.session(&cur.cap).give(Item::Batch { drive: cur.drive.clone(), port: 0, batch });
                        budget -= 1;
                    }
                    None => {
                        let items = cur.current.take().expect("open file").finish(&cur.drive, &stage);
                        output.session(&cur.cap).give_iterator(items.into_iter());
                    }
                }
            }
            if !pending.is_empty() {
                activator.activate();
            }
        }
    })
}

/// `can_decode` as an operator.
pub fn can_decode<'s>(input: StreamVec<'s, u64, Item>, id: &str, spec: CanDecodeSpec) -> StreamVec<'s, u64, Item> {
    // Output ports: signals, and kinematics when configured.
    let ports = 1 + usize::from(spec.kinematics.is_some());
    let mut decoder = CanDecoder::new(spec);
    let mut open: Vec<(u64, Arc<str>)> = Vec::new();
    input.unary_frontier(Pipeline, &format!("can_decode:{id}"), move |_cap, _info| {
        move |(input, frontier), output| {
            input.for_each(|cap, data| {
                let mut s = output.session(&cap);
                for item in data.drain(..) {
                    if let Item::Batch { drive, batch, .. } = item {
                        if !open.iter().any(|(t, d)| *t == time_of(&cap) && *d == drive) {
                            open.push((time_of(&cap), drive.clone()));
                        }
                        if batch.num_columns() == 0 {
                            // The drive marker: passed on to every output port.
                            for port in 0..ports {
                                s.give(Item::Batch { drive: drive.clone(), port, batch: batch.clone() });
                            }
                            continue;
                        }
                        for (port, b) in decoder.process(&drive, &batch) {
                            s.give(Item::Batch { drive: drive.clone(), port, batch: b });
                        }
                    }
                }
            });
            open.retain(|(t, d)| {
                let live = frontier.less_equal(t);
                if !live {
                    decoder.finish_drive(d);
                }
                live
            });
        }
    })
}

/// `parquet_sink` as an operator: writes as batches arrive, commits on the frontier.
pub fn parquet_sink<'s>(input: StreamVec<'s, u64, Item>, id: &str, layout: Layout) -> StreamVec<'s, u64, Item> {
    let stage = id.to_string();
    let table = layout.table.clone();
    let mut writers: HashMap<u64, (Capability<u64>, Arc<str>, DriveWriter, bool)> = HashMap::new();
    // Per drive: source files the upstream stage reported a fault for, with the reason.
    let mut faults: HashMap<u64, HashMap<String, String>> = HashMap::new();
    input.unary_frontier(Pipeline, &format!("parquet_sink:{id}"), move |_cap, _info| {
        move |(input, frontier), output| {
            input.for_each(|cap, data| {
                for item in data.drain(..) {
                    if let Item::Issue(i) = &item
                        && let Some(file) = &i.file
                    {
                        // Tables name source files by path or by file name.
                        let of_drive = faults.entry(time_of(&cap)).or_default();
                        of_drive.insert(file.clone(), i.reason.clone());
                        if let Some(name) = Path::new(file).file_name() {
                            of_drive.insert(name.to_string_lossy().into_owned(), i.reason.clone());
                        }
                        continue;
                    }
                    if let Item::Batch { drive, batch, .. } = item {
                        let t = time_of(&cap);
                        let entry = writers.entry(t).or_insert_with(|| {
                            (
                                cap.retain_least(output.output_index()).expect("a drive's data has one time"),
                                drive.clone(),
                                DriveWriter::new(layout.clone(), &drive),
                                false,
                            )
                        });
                        if entry.3 {
                            continue;
                        }
                        if let Err(e) = entry.2.write(&batch) {
                            entry.3 = true;
                            output.session(&entry.0).give(issue(
                                &drive,
                                None,
                                &stage,
                                "write_failed",
                                e.to_string(),
                                None,
                            ));
                        }
                    }
                }
            });
            let done: Vec<u64> = writers.keys().copied().filter(|t| !frontier.less_equal(t)).collect();
            faults.retain(|t, _| frontier.less_equal(t) || writers.contains_key(t));
            for t in done {
                let (cap, drive, mut w, failed) = writers.remove(&t).expect("present");
                let mut s = output.session(&cap);
                if failed {
                    w.abort();
                    continue;
                }
                if let Err(e) = w.flag_faulted_files(&faults.remove(&t).unwrap_or_default()) {
                    s.give(issue(&drive, None, &stage, "write_failed", e.to_string(), None));
                    w.abort();
                    continue;
                }
                match w.commit() {
                    Ok((rows, files)) => {
                        s.give(Item::Stat(format!("rows/{table}"), rows as i64));
                        s.give(Item::Stat(format!("files/{table}"), files as i64));
                    }
                    Err(e) => s.give(issue(&drive, None, &stage, "commit_failed", e.to_string(), None)),
                }
            }
        }
    })
}

/// Writes the run's issues into the `quarantine` table, one partition per drive.
pub fn quarantine_sink<'s>(input: StreamVec<'s, u64, Item>, layout: Layout) -> StreamVec<'s, u64, Item> {
    let mut pending: HashMap<u64, (Capability<u64>, Vec<Arc<Issue>>)> = HashMap::new();
    input.unary_frontier(Pipeline, "quarantine", move |_cap, _info| {
        move |(input, frontier), output| {
            input.for_each(|cap, data| {
                for item in data.drain(..) {
                    if let Item::Issue(i) = item {
                        pending
                            .entry(time_of(&cap))
                            .or_insert_with(|| {
                                (
                                    cap.retain_least(output.output_index()).expect("a drive's data has one time"),
                                    Vec::new(),
                                )
                            })
                            .1
                            .push(i);
                    }
                }
            });
            let done: Vec<u64> = pending.keys().copied().filter(|t| !frontier.less_equal(t)).collect();
            for t in done {
                let (cap, issues) = pending.remove(&t).expect("present");
                let batch = issues_batch(&issues);
                let mut w = DriveWriter::new(layout.clone(), &issues[0].drive);
                let res = w.write(&batch).and_then(|_| w.commit());
                let mut s = output.session(&cap);
                match res {
                    Ok((rows, files)) => {
                        s.give(Item::Stat("rows/quarantine".into(), rows as i64));
                        s.give(Item::Stat("files/quarantine".into(), files as i64));
                    }
                    // Reported, not re-quarantined: the summary still lists every issue.
                    Err(e) => eprintln!("error: cannot write quarantine rows of drive {}: {e}", issues[0].drive),
                }
            }
        }
    })
}

fn issues_batch(issues: &[Arc<Issue>]) -> RecordBatch {
    let mut sorted: Vec<&Issue> = issues.iter().map(|i| i.as_ref()).collect();
    sorted.sort_by(|a, b| (&a.file, &a.stage, &a.reason, &a.message).cmp(&(&b.file, &b.stage, &b.reason, &b.message)));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(sorted.iter().map(|i| i.file.clone()).collect::<Vec<_>>())),
        Arc::new(StringArray::from_iter_values(sorted.iter().map(|i| i.stage.as_str()))),
        Arc::new(StringArray::from_iter_values(sorted.iter().map(|i| i.reason.as_str()))),
        Arc::new(StringArray::from_iter_values(sorted.iter().map(|i| i.message.as_str()))),
        Arc::new(UInt64Array::from(sorted.iter().map(|i| i.bad_lines).collect::<Vec<_>>())),
    ];
    RecordBatch::try_new(quarantine_schema(), cols).expect("quarantine schema")
}

/// The time of a capability for one drive (every message of a drive carries one time).
fn time_of(cap: &InputCapability<u64>) -> u64 {
    *cap.least().expect("a drive's data has one time")
}
