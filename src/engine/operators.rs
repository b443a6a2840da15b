//! Stages as timely operators. Sources produce a bounded number of batches per activation and
//! reschedule themselves, so a long drive never sits in memory whole; sinks write batches as
//! they arrive and commit a drive when the input frontier passes its timestamp.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use arrow::array::{ArrayRef, StringArray, UInt64Array};
use arrow::record_batch::RecordBatch;
use timely::dataflow::StreamVec;
use timely::dataflow::channels::pact::Pipeline;
use timely::dataflow::operators::generic::Operator;
use timely::dataflow::operators::{Capability, InputCapability};

use super::{Issue, Item};
use crate::can::reader::{LogReader, ReadError};
use crate::drive::{self, DriveTask};
use crate::schema::quarantine_schema;
use crate::sinks::parquet::{DriveWriter, Layout};
use crate::stages::can_decode::{CanDecodeSpec, CanDecoder};
use crate::stages::can_read::CanReadSpec;

/// Batches a source emits per activation before yielding to downstream operators.
const BATCHES_PER_ACTIVATION: usize = 4;

struct DriveRead {
    cap: Capability<u64>,
    drive: Arc<str>,
    files: VecDeque<std::path::PathBuf>,
    reader: Option<LogReader>,
}

fn issue(
    drive: &Arc<str>,
    file: Option<&std::path::Path>,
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

/// `can_read` as a source operator over the drives routed to this worker.
pub fn can_read<'s>(
    drives: StreamVec<'s, u64, DriveTask>,
    id: &str,
    spec: CanReadSpec,
    default_globs: &[String],
) -> StreamVec<'s, u64, Item> {
    let stage = id.to_string();
    let globs = drive::globset(spec.globs(default_globs)).expect("validated globs");
    let scope = drives.scope();
    drives.unary_frontier(Pipeline, &format!("can_read:{id}"), move |_cap, info| {
        let activator = scope.activator_for(info.address.clone());
        let mut pending: VecDeque<DriveRead> = VecDeque::new();
        move |(input, _frontier), output| {
            input.for_each(|cap, data| {
                for task in data.drain(..) {
                    let cap = cap.delayed(&task.seq, output.output_index());
                    let drive: Arc<str> = task.id.as_str().into();
                    let files = match drive::files(&task.dir, &globs) {
                        Ok(f) => f,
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
                        output.session(&cap).give(issue(
                            &drive,
                            Some(&task.dir),
                            &stage,
                            "no_can_files",
                            "no CAN log matches the drive's globs".into(),
                            None,
                        ));
                    }
                    output.session(&cap).give(Item::Stat("drives".into(), 1));
                    pending.push_back(DriveRead { cap, drive, files: files.into(), reader: None });
                }
            });
            let mut budget = BATCHES_PER_ACTIVATION;
            while budget > 0 {
                let Some(cur) = pending.front_mut() else {
                    break;
                };
                if cur.reader.is_none() {
                    let Some(path) = cur.files.pop_front() else {
                        pending.pop_front();
                        continue;
                    };
                    match LogReader::open(&path, spec.format, spec.batch_rows) {
                        Ok(r) => cur.reader = Some(r),
                        Err(e) => {
                            let item = issue(&cur.drive, Some(&path), &stage, e.code(), e.to_string(), None);
                            output.session(&cur.cap).give(item);
                            continue;
                        }
                    }
                }
                let reader = cur.reader.as_mut().expect("reader");
                match reader.next_batch() {
                    Ok(Some(batch)) => {
                        output.session(&cur.cap).give(Item::Batch { drive: cur.drive.clone(), port: 0, batch });
                        budget -= 1;
                    }
                    Ok(None) => finish_file(cur, &stage, output, None),
                    Err(e) => finish_file(cur, &stage, output, Some(e)),
                }
            }
            if !pending.is_empty() {
                activator.activate();
            }
        }
    })
}

fn finish_file(
    cur: &mut DriveRead,
    stage: &str,
    output: &mut timely::dataflow::operators::generic::OutputBuilderSession<
        '_,
        u64,
        timely::container::CapacityContainerBuilder<Vec<Item>>,
    >,
    err: Option<ReadError>,
) {
    let reader = cur.reader.take().expect("reader");
    let rep = reader.report();
    let mut s = output.session(&cur.cap);
    s.give(Item::Stat("frames".into(), rep.frames as i64));
    s.give(Item::Stat("files/can_logs".into(), 1));
    if rep.bad_lines > 0 {
        s.give(Item::Stat("bad_lines".into(), rep.bad_lines as i64));
        s.give(issue(
            &cur.drive,
            Some(reader.path()),
            stage,
            "malformed_lines",
            rep.bad_summary(),
            Some(rep.bad_lines),
        ));
    }
    if let Some(e) = err {
        s.give(issue(
            &cur.drive,
            Some(reader.path()),
            stage,
            e.code(),
            format!("{e} (frames before it are kept)"),
            None,
        ));
    }
}

/// `can_decode` as an operator.
pub fn can_decode<'s>(input: StreamVec<'s, u64, Item>, id: &str, spec: CanDecodeSpec) -> StreamVec<'s, u64, Item> {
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
    input.unary_frontier(Pipeline, &format!("parquet_sink:{id}"), move |_cap, _info| {
        move |(input, frontier), output| {
            input.for_each(|cap, data| {
                for item in data.drain(..) {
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
            for t in done {
                let (cap, drive, w, failed) = writers.remove(&t).expect("present");
                let mut s = output.session(&cap);
                if failed {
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
