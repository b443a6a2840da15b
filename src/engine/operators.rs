//! Timely operators that wrap any stage: sources, operators of any number of inputs, and the
//! implicit quarantine sink. They own the drive lifecycle: every stream carries an explicit
//! `Start` and `End` of each drive, an operator's `on_drive_end` runs once all its inputs have
//! ended the drive, and the end is then forwarded. Nothing here waits for the frontier: it only
//! says the run is done.

use std::cell::RefCell;
use std::collections::{HashMap, HashSet, VecDeque};
use std::rc::Rc;
use std::sync::Arc;

use arrow::array::{ArrayRef, StringArray, UInt64Array};
use arrow::record_batch::RecordBatch;
use timely::dataflow::StreamVec;
use timely::dataflow::channels::pact::Pipeline;
use timely::dataflow::operators::Capability;
use timely::dataflow::operators::Concatenate;
use timely::dataflow::operators::generic::Operator as _;
use timely::dataflow::operators::vec::Map;
use timely::scheduling::Activator;

use crate::domain::schema::{TableKind, quarantine_schema};
use crate::run::drive::DriveTask;
use crate::sinks::parquet::{DriveWriter, Layout};
use crate::stage::{DriveCtx, InputMode, Issue, Operator, Out, Progress, Reason, Source, StatKey, StopFlag};

/// Batches a source emits per activation before yielding to downstream operators.
pub const BATCHES_PER_ACTIVATION: usize = 4;

/// What flows between operators inside a worker.
#[derive(Clone)]
pub enum Msg {
    /// A drive starts on this stream.
    Start(Arc<DriveCtx>),
    /// A batch of drive `seq` on output port `port`.
    Batch {
        /// The drive.
        seq: u64,
        /// Output port of the producing stage.
        port: usize,
        /// The rows.
        batch: RecordBatch,
    },
    /// A file of drive `seq` ended in a fault (passed on through every later stage).
    Fault(u64, Arc<Issue>),
    /// A problem with drive `seq` to quarantine (side output: read by the quarantine sink only).
    Issue(u64, Arc<Issue>),
    /// A statistic for the run summary: (key, amount) (side output).
    Stat(StatKey, i64),
    /// Drive `seq`'s part of the dataset statistics, of a table that committed it (side
    /// output: read by the quarantine sink, which hands it to the manifest).
    Parts(u64, Arc<Vec<(crate::domain::stats::Key, crate::domain::stats::Part)>>),
    /// A drive ended on the worker that held it, and how (side output of the quarantine sink,
    /// gathered on worker 0 for the summary of the whole cluster), with its manifest entry
    /// (JSON) where process 0 writes it (in a cluster).
    Ended(String, Outcome, Option<String>),
    /// The drive ends on this stream.
    End(u64),
}

impl Msg {
    /// Whether a consumer of output port `port` sees this message.
    pub fn for_port(&self, port: usize) -> bool {
        match self {
            Msg::Batch { port: p, .. } => *p == port,
            Msg::Start(_) | Msg::End(_) | Msg::Fault(..) => true,
            Msg::Issue(..) | Msg::Stat(..) | Msg::Parts(..) | Msg::Ended(..) => false,
        }
    }
}

/// Turns a hook's output into messages of drive `seq`, in emission order per kind: issues and
/// statistics, then batches, then faults (a fault flags the rows of its file emitted before it).
fn messages(ctx: &DriveCtx, mut out: Out) -> impl Iterator<Item = Msg> {
    let seq = ctx.seq;
    if ctx.origin.is_some() {
        // A drive read from object storage: its files are named by their URLs, not their copies.
        for i in &mut out.issues {
            i.file = i.file.take().map(|f| ctx.shown(&f));
        }
        for f in &mut out.faults {
            if let Some(file) = &f.file {
                let file = Some(ctx.shown(file));
                *f = Arc::new(Issue { file, ..(**f).clone() });
            }
        }
    }
    let issues = out.issues.into_iter().map(move |i| Msg::Issue(seq, Arc::new(i)));
    let stats = out.stats.into_iter().map(|(k, n)| Msg::Stat(k, n));
    let parts = (!out.parts.is_empty()).then(|| Msg::Parts(seq, Arc::new(out.parts)));
    let stats = stats.chain(parts);
    let faults = out.faults.into_iter().map(move |f| Msg::Fault(seq, f));
    let batches = out.batches.into_iter().map(move |(port, batch)| Msg::Batch { seq, port, batch });
    issues.chain(stats).chain(batches).chain(faults)
}

/// A worker-local gate between a stage with buffered inputs and the sources that feed only its
/// streamed inputs: a source does not read a drive until the stage has all of the drive's
/// buffered inputs, so memory holds those (small) and a few batches of the streamed ones.
#[derive(Clone, Default)]
pub struct Gate(Rc<RefCell<GateState>>);

#[derive(Default)]
struct GateState {
    open: HashSet<u64>,
    waiters: Vec<Activator>,
}

impl Gate {
    /// Whether drive `seq` may stream.
    pub fn is_open(&self, seq: u64) -> bool {
        self.0.borrow().open.contains(&seq)
    }

    fn open(&self, seq: u64) {
        let mut s = self.0.borrow_mut();
        s.open.insert(seq);
        for a in &s.waiters {
            a.activate();
        }
    }

    fn forget(&self, seq: u64) {
        self.0.borrow_mut().open.remove(&seq);
    }

    fn wake(&self, a: Activator) {
        self.0.borrow_mut().waiters.push(a);
    }
}

struct SourceDrive {
    cap: Capability<u64>,
    ctx: Arc<DriveCtx>,
    started: bool,
}

/// A source stage as an operator over the drives this worker took, one drive at a time. A
/// drive's `Start` goes out when it arrives, its batches once every gate it waits on is open,
/// at most `BATCHES_PER_ACTIVATION` per activation (the operator reschedules itself, so
/// downstream operators drain them first and memory stays bounded).
pub fn source<'s>(
    drives: StreamVec<'s, u64, DriveTask>,
    id: &str,
    mut src: Box<dyn Source>,
    gates: Vec<Gate>,
    stop: StopFlag,
    first: bool,
) -> StreamVec<'s, u64, Msg> {
    let stage = id.to_string();
    let scope = drives.scope();
    drives.unary_frontier(Pipeline, &format!("source:{id}"), move |_cap, info| {
        let activator = scope.activator_for(info.address.clone());
        for g in &gates {
            g.wake(activator.clone());
        }
        let mut pending: VecDeque<SourceDrive> = VecDeque::new();
        move |(input, _frontier), output| {
            input.for_each(|cap, data| {
                for task in data.drain(..) {
                    let cap = cap.delayed(&task.seq, output.output_index());
                    let ctx = Arc::new(task.ctx());
                    output.session(&cap).give(Msg::Start(ctx.clone()));
                    pending.push_back(SourceDrive { cap, ctx, started: false });
                }
            });
            let mut budget = BATCHES_PER_ACTIVATION;
            while budget > 0 {
                let Some(cur) = pending.front_mut() else { break };
                let mut out = Out::new(&stage);
                if !cur.started {
                    cur.started = true;
                    // The first source reports the objects of the drive that could not be read.
                    for (url, why) in cur.ctx.origin.iter().filter(|_| first).flat_map(|o| &o.failed) {
                        let mut i = Issue::new(&cur.ctx, Reason::IoError, format!("cannot read: {why}"));
                        i.file = Some(url.clone());
                        out.issue(i);
                    }
                    src.start_drive(&cur.ctx, &mut out);
                }
                // Asked to stop: the drive ends here (its sinks abandon it).
                let stopping = stop.is_set();
                if !stopping && gates.iter().any(|g| !g.is_open(cur.ctx.seq)) {
                    output.session(&cur.cap).give_iterator(messages(&cur.ctx, out));
                    // Woken by the gate.
                    return;
                }
                let progress = if stopping { Progress::Done } else { src.poll(&cur.ctx, budget, &mut out) };
                budget = budget.saturating_sub(out.batches.len().max(1));
                output.session(&cur.cap).give_iterator(messages(&cur.ctx, out));
                if progress == Progress::Done {
                    let done = pending.pop_front().expect("front");
                    output.session(&done.cap).give(Msg::End(done.ctx.seq));
                }
            }
            if !pending.is_empty() {
                activator.activate();
            }
        }
    })
}

struct OpDrive {
    cap: Capability<u64>,
    ctx: Arc<DriveCtx>,
    ended: Vec<bool>,
    /// Messages of streamed inputs that came before every buffered input ended the drive.
    held: Vec<(usize, Msg)>,
    gate_open: bool,
}

/// Any operator stage over its inputs (each an upstream stream already filtered to the port
/// it reads). With buffered inputs, batches of streamed inputs of a drive are held until every
/// buffered input has ended the drive; `gate` is opened then, so the sources that feed only
/// streamed inputs start reading it.
// long: one timely operator: its closure holds the per-drive buffers, gates and instance
// that every input arm and the frontier handling share.
pub fn operator<'s>(
    inputs: Vec<StreamVec<'s, u64, Msg>>,
    modes: Vec<InputMode>,
    id: &str,
    mut op: Box<dyn Operator>,
    gate: Option<Gate>,
) -> StreamVec<'s, u64, Msg> {
    let stage = id.to_string();
    let n = inputs.len();
    let scope = inputs[0].scope();
    let tagged: Vec<StreamVec<'s, u64, (usize, Msg)>> =
        inputs.into_iter().enumerate().map(|(i, s)| s.map(move |m| (i, m))).collect();
    let merged = if n == 1 { tagged.into_iter().next().expect("one input") } else { scope.concatenate(tagged) };
    let buffered: Vec<bool> = modes.iter().map(|m| *m == InputMode::Buffered).collect();
    let mut drives: HashMap<u64, OpDrive> = HashMap::new();
    // Drives whose end the operator is still emitting output for (`drain_drive`), in order.
    let mut draining: VecDeque<(Capability<u64>, Arc<DriveCtx>)> = VecDeque::new();
    merged.unary_frontier(Pipeline, &format!("stage:{id}"), move |_cap, info| {
        let activator = scope.activator_for(info.address.clone());
        move |(input, _frontier), output| {
            input.for_each(|cap, data| {
                for (i, msg) in data.drain(..) {
                    let seq = match &msg {
                        Msg::Start(c) => c.seq,
                        Msg::Batch { seq, .. } | Msg::Fault(seq, _) | Msg::End(seq) => *seq,
                        Msg::Issue(..) | Msg::Stat(..) | Msg::Parts(..) | Msg::Ended(..) => continue,
                    };
                    if let Msg::Start(ctx) = &msg
                        && !drives.contains_key(&seq)
                    {
                        let cap = cap.retain_least(output.output_index()).expect("a drive's data has one time");
                        let mut out = Out::new(&stage);
                        op.on_drive_start(ctx, &mut out);
                        {
                            let mut s = output.session(&cap);
                            s.give(Msg::Start(ctx.clone()));
                            s.give_iterator(messages(ctx, out));
                        }
                        let gate_open = !buffered.iter().any(|b| *b);
                        if gate_open && let Some(g) = &gate {
                            g.open(seq);
                        }
                        drives.insert(
                            seq,
                            OpDrive { cap, ctx: ctx.clone(), ended: vec![false; n], held: Vec::new(), gate_open },
                        );
                    }
                    let Some(d) = drives.get_mut(&seq) else {
                        panic!("stage {stage}: a message of drive {seq} before its start");
                    };
                    if !buffered[i] && !d.gate_open && !matches!(msg, Msg::Start(_)) {
                        d.held.push((i, msg));
                        continue;
                    }
                    deliver(&mut *op, &stage, d, i, msg, &buffered, gate.as_ref(), output);
                    if d.ended.iter().all(|e| *e) {
                        let d = drives.remove(&seq).expect("present");
                        let mut out = Out::new(&stage);
                        op.on_drive_end(&d.ctx, &mut out);
                        output.session(&d.cap).give_iterator(messages(&d.ctx, out));
                        draining.push_back((d.cap, d.ctx));
                    }
                }
            });
            // The drives' last output, a few batches per activation (so downstream operators
            // drain them first), then their ends.
            let mut budget = BATCHES_PER_ACTIVATION;
            while budget > 0 {
                let Some((cap, ctx)) = draining.front() else { break };
                let mut out = Out::new(&stage);
                let progress = op.drain_drive(ctx, budget, &mut out);
                budget = budget.saturating_sub(out.batches.len().max(1));
                output.session(cap).give_iterator(messages(ctx, out));
                if progress == Progress::Done {
                    let (cap, ctx) = draining.pop_front().expect("front");
                    output.session(&cap).give(Msg::End(ctx.seq));
                    if let Some(g) = &gate {
                        g.forget(ctx.seq);
                    }
                }
            }
            if !draining.is_empty() {
                activator.activate();
            }
        }
    })
}

type Output<'a> = timely::dataflow::operators::generic::OutputBuilderSession<
    'a,
    u64,
    timely::container::CapacityContainerBuilder<Vec<Msg>>,
>;

/// Calls the hook for one message of input `i` (and, once every buffered input has ended the
/// drive, for the streamed messages held until then).
#[allow(clippy::too_many_arguments)]
fn deliver(
    op: &mut dyn Operator,
    stage: &str,
    d: &mut OpDrive,
    i: usize,
    msg: Msg,
    buffered: &[bool],
    gate: Option<&Gate>,
    output: &mut Output<'_>,
) {
    let mut out = Out::new(stage);
    match msg {
        Msg::Batch { batch, .. } => op.on_batch(&d.ctx, i, &batch, &mut out),
        Msg::Fault(_, f) => op.on_file_fault(&d.ctx, i, &f, &mut out),
        Msg::End(_) => d.ended[i] = true,
        Msg::Start(_) | Msg::Issue(..) | Msg::Stat(..) | Msg::Parts(..) | Msg::Ended(..) => {}
    }
    output.session(&d.cap).give_iterator(messages(&d.ctx, out));
    let all_buffered = buffered.iter().zip(&d.ended).all(|(b, e)| !b || *e);
    if !d.gate_open && all_buffered {
        d.gate_open = true;
        if let Some(g) = gate {
            g.open(d.ctx.seq);
        }
        for (j, m) in std::mem::take(&mut d.held) {
            deliver(op, stage, d, j, m, buffered, gate, output);
        }
    }
}

struct QDrive {
    cap: Capability<u64>,
    ctx: Arc<DriveCtx>,
    ends: usize,
    issues: Vec<Arc<Issue>>,
    parts: Vec<(crate::domain::stats::Key, crate::domain::stats::Part)>,
}

/// Writes the run's issues into the `quarantine` table, one partition per drive, committed
/// like any table once every stage (`stages` of them, each a concatenated input) has ended the
/// drive: a drive without issues commits an empty partition, which removes the rows of an
/// earlier run. `done` is told each drive that is complete on this worker. Once the run is
/// asked to stop, a drive's rows are abandoned instead.
// long: one timely operator whose closure holds each drive's issue rows and the commit of its
// quarantine partition; the arms for batches, drive ends and a stop share that state.
pub fn quarantine_sink<'s>(
    input: StreamVec<'s, u64, Msg>,
    stages: usize,
    layout: Layout,
    stop: StopFlag,
    mut done: impl FnMut(DriveDone) -> (Outcome, Option<String>) + 'static,
) -> StreamVec<'s, u64, Msg> {
    let mut drives: HashMap<u64, QDrive> = HashMap::new();
    input.unary_frontier(Pipeline, "quarantine", move |_cap, _info| {
        move |(input, _frontier), output| {
            input.for_each(|cap, data| {
                for msg in data.drain(..) {
                    let seq = match &msg {
                        Msg::Start(ctx) => {
                            drives.entry(ctx.seq).or_insert_with(|| QDrive {
                                cap: cap.retain_least(output.output_index()).expect("one time"),
                                ctx: ctx.clone(),
                                ends: 0,
                                issues: Vec::new(),
                                parts: Vec::new(),
                            });
                            continue;
                        }
                        Msg::Issue(seq, i) => {
                            drives
                                .get_mut(seq)
                                .expect("a drive's start comes before its issues")
                                .issues
                                .push(i.clone());
                            continue;
                        }
                        Msg::Parts(seq, p) => {
                            let d = drives.get_mut(seq).expect("a drive's start comes before its statistics");
                            d.parts.extend(p.iter().cloned());
                            continue;
                        }
                        Msg::End(seq) => *seq,
                        _ => continue,
                    };
                    let d = drives.get_mut(&seq).expect("a drive's start comes before its end");
                    d.ends += 1;
                    if d.ends < stages {
                        continue;
                    }
                    let d = drives.remove(&seq).expect("present");
                    let mut s = output.session(&d.cap);
                    let mut w = DriveWriter::new(layout.clone(), &d.ctx.id);
                    // A drive a sink could not write is not committed, whatever else was.
                    let mut committed =
                        !d.issues.iter().any(|i| matches!(i.reason, Reason::WriteFailed | Reason::CommitFailed));
                    let res = if d.issues.is_empty() { Ok(()) } else { w.write(&issues_batch(&d.issues)) };
                    if stop.is_set() {
                        w.abort();
                        committed = false;
                        tracing::info!(drive = %d.ctx.id, "drive abandoned: the run was asked to stop");
                    } else {
                        match res.and_then(|_| w.commit()) {
                            Ok((rows, files)) => {
                                s.give(Msg::Stat(StatKey::Rows(TableKind::Quarantine.name().into()), rows as i64));
                                s.give(Msg::Stat(StatKey::Files(TableKind::Quarantine.name().into()), files as i64));
                            }
                            // Reported, not re-quarantined: the summary still lists every issue.
                            Err(e) => {
                                committed = false;
                                tracing::error!(drive = %d.ctx.id, "cannot write the quarantine rows: {e}")
                            }
                        }
                    }
                    tracing::debug!(drive = %d.ctx.id, committed, "drive done");
                    let rejected = d.issues.iter().any(|i| i.reason.rejects());
                    let mut stats = std::collections::BTreeMap::new();
                    for (k, p) in d.parts {
                        stats.entry(k).or_insert_with(|| crate::domain::stats::Part::empty(0)).merge(&p);
                    }
                    let stats = stats.into_iter().collect();
                    let (outcome, entry) = done(DriveDone { seq, issues: d.issues.len(), rejected, committed, stats });
                    s.give(Msg::Ended(d.ctx.id.to_string(), outcome, entry));
                }
            });
        }
    })
}

/// How a drive's run ended, for the summary and the exit status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub enum Outcome {
    /// Every table committed it, and its manifest entry is written.
    Committed,
    /// Committed, but nothing of it reached a table other than the quarantine, and a file of it
    /// (or the drive) was rejected: its files failed, or it has none.
    Quarantined,
    /// Not committed (a write failed, or the run stopped): a rerun does it.
    Failed,
}

/// How a drive ended on the worker that held it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DriveDone {
    /// The drive's dataflow timestamp.
    pub seq: u64,
    /// Quarantine rows it got.
    pub issues: usize,
    /// One of them rejected a file or the drive whole ([`Reason::rejects`]).
    pub rejected: bool,
    /// Its part of the dataset statistics, from every table that committed it.
    pub stats: Vec<(crate::domain::stats::Key, crate::domain::stats::Part)>,
    /// Every table committed it (not abandoned on a stop, no write failed).
    pub committed: bool,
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
