//! `events`: driving events found by rules over a kinematics-like table (the CAN kinematics,
//! the dataset's per-frame labels, or a model's predictions), one `events` row per event. How
//! rules are evaluated is in [`crate::domain::events`]; this file reads them from the pipeline and feeds
//! them a drive's rows.
//!
//! ```yaml
//! - id: events
//!   type: events
//!   input: decode.kinematics     # any table with a time column and the signals the rules read
//!   rate_hz: 10                  # the grid the rules run on
//!   time: can_time               # default: `can_time` where the input has it, else `time`
//!   group_by: model              # one event stream per value (a predictions table's models)
//!   source: ground_truth         # the `source` column where there is no `group_by`
//!   gap_periods: 5               # no signal across more than 5 of its mean sample periods
//!   max_gap_s: ~                 # or across more than this many seconds
//!   segment_gap_s: 2.0           # no row at all for longer than this cuts the grid
//!   derive:                      # derived signals, in order, by name
//!     accel_mps2: derivative(speed_kmh) / 3.6
//!   exclusive:                   # event types that cannot hold at once: the best score stays
//!     heading: [left_turn, right_turn]
//!   rules:
//!     - event: hard_brake
//!       enter: -accel_mps2 > 2.7 AND speed_kmh > 25
//!       enter_for_s: 0.6         # enter must hold this long
//!       exit: accel_mps2 > -0.3  # default: NOT enter
//!       start_while: accel_mps2 < -0.3   # the start moves back over these instants
//!       ends_with: speed_kmh > 5 # kept only where this holds at its end (default: any end)
//!       min_duration_s: 0        # shorter events are dropped
//!       merge_gap_s: 0           # closer events are joined
//!       peak: -accel_mps2        # the rule's main signal; default its enter's first number
//!       peak_by: max             # max | min | abs
//!       unless: [stop]           # dropped where it overlaps one of these events
//!       keep_if: event_min(speed_kmh) > 25   # over the whole event; dropped where false
//!       score: -event_min(accel_mps2)        # how well it explains the signals (groups)
//! ```
//!
//! Instead of `rate_hz`, `derive` and `rules`, `rules_from: events.yaml` takes them from the
//! first `events` stage of another pipeline file (`events.yaml#id` names the stage), so one
//! rule set serves the ground truth and a model's predictions.
//!
//! The lead car's distance and relative speed exist only while `lead_present` is true (as in
//! the dataset builder). Rows of augmented clips (`augmentation` not null) are left out and
//! counted (the summary's `filtered:` line).
//!
//! Outputs: `events` (the events table) and `observed` (per source, the spans of the CAN clock
//! where every signal the rules read was known: where an event could be seen at all; the
//! evaluation does not score reference events outside them). The counter [`EVENTS`] per event type (the summary's
//! `events:` lines).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, Float64Array, ListBuilder, RecordBatch, StringArray, StringBuilder,
    TimestampNanosecondArray, UInt32Array,
};
use arrow::datatypes::{DataType, Float64Type, Int64Type, SchemaRef, TimeUnit, TimestampNanosecondType};
use serde::{Deserialize, Serialize};

use super::StageKind;
use crate::config::yaml::{Node, Pos};
use crate::config::{Ctx, Problems, stage_config};
use crate::domain::events::{Exclusive, Found, PeakBy, Resampler, Rule, RuleSet, Samples, Signal, digest};
use crate::domain::expr::{self, Ty};
use crate::domain::schema::TableKind;
pub use crate::domain::schema::{event_spans_schema, events_schema};
use crate::stage::{
    Counter, DriveCtx, InputSlot, Instance, Issue, Operator, Out, Port, Reason, Report, Stage, StageCounts, WorkerCtx,
};

/// The registry entry.
pub const KIND: StageKind = StageKind {
    name: "events",
    inputs: &[InputSlot::ANY],
    parse,
    keys: super::keys_of::<EventsSpec>,
    counters: &[&EVENTS, &super::FILTERED],
};

/// Events found, per event type (part `[event]`).
pub static EVENTS: Counter = Counter { name: "events", about: "events found, per event type" };

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct EventsSpec {
    /// Take `rate_hz`, `derive` and `rules` from the first `events` stage of another pipeline file (`file.yaml`, or `file.yaml#id` for a stage by id).
    #[serde(default)]
    rules_from: Option<String>,
    /// The grid the rules run on, instants per second.
    #[serde(default)]
    rate_hz: Option<f64>,
    /// The time column (default: `can_time` where the input has it, else `time`).
    #[serde(default)]
    time: Option<String>,
    /// One event stream per value of this column (a predictions table's `model`).
    #[serde(default)]
    group_by: Option<String>,
    /// The `source` column's value where there is no `group_by`.
    #[serde(default)]
    source: Option<String>,
    /// No signal is interpolated across more than this many of its mean sample periods.
    #[serde(default = "super::align::default_gap_periods")]
    gap_periods: f64,
    /// Or across more than this many seconds.
    #[serde(default)]
    max_gap_s: Option<f64>,
    /// No row at all for longer than this cuts the grid, seconds.
    #[serde(default = "default_segment_gap_s")]
    segment_gap_s: f64,
    /// Derived signals by name, in order: expressions over the input's columns and earlier derived signals.
    #[serde(default)]
    derive: BTreeMap<String, String>,
    /// The rules, one event type each.
    #[serde(default)]
    rules: Vec<RuleSpec>,
    /// Groups of event types that cannot hold at once, by name: where their events overlap, the one with the highest `score` stays.
    #[serde(default)]
    exclusive: BTreeMap<String, Vec<String>>,
}

fn default_segment_gap_s() -> f64 {
    2.0
}

/// The rule set's keys (what `rules_from` takes from another file, and what the hash covers).
#[derive(Debug, Clone, Serialize)]
struct RuleSetSpec {
    rate_hz: f64,
    derive: Vec<(String, String)>,
    rules: Vec<RuleSpec>,
    exclusive: BTreeMap<String, Vec<String>>,
}

#[derive(Debug, Clone, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct RuleSpec {
    /// The event's name.
    event: String,
    /// The condition that starts the event.
    enter: String,
    /// The condition that ends it (default: `NOT enter`).
    #[serde(default)]
    exit: Option<String>,
    /// The start moves back over the instants before it where this holds.
    #[serde(default)]
    start_while: Option<String>,
    /// The event is kept only where this holds at its end.
    #[serde(default)]
    ends_with: Option<String>,
    /// `enter` must hold this long before the event starts, seconds.
    #[serde(default)]
    enter_for_s: f64,
    /// Shorter events are dropped, seconds.
    #[serde(default)]
    min_duration_s: f64,
    /// Events of the rule closer than this are joined, seconds.
    #[serde(default)]
    merge_gap_s: f64,
    /// The rule's main signal, whose peak the event reports (default: the first number `enter` compares).
    #[serde(default)]
    peak: Option<String>,
    /// `max`, `min` or `abs`: which extreme of `peak` is the peak.
    #[serde(default)]
    peak_by: PeakBy,
    /// The event is dropped where it overlaps one of these events.
    #[serde(default)]
    unless: Vec<String>,
    /// A condition over the whole event (signals through `event_min`, `event_max`, `event_mean`, `event_integral`): events where it does not hold are dropped.
    #[serde(default)]
    keep_if: Option<String>,
    /// A number over the whole event (as `keep_if`): how well it explains the signals; the highest wins within an exclusive group.
    #[serde(default)]
    score: Option<String>,
}

/// The stage of another file that `rules_from` names, with that file; `Some(None)` where the
/// stage has its own rules, `None` on a problem (recorded).
fn rule_set_node(node: &Node, spec: &EventsSpec, ctx: &mut Ctx<'_>) -> Option<Option<(Node, std::path::PathBuf)>> {
    let Some(from) = &spec.rules_from else { return Some(None) };
    let pos = super::pos_of(node, "rules_from");
    if spec.rate_hz.is_some() || !spec.derive.is_empty() || !spec.rules.is_empty() || !spec.exclusive.is_empty() {
        ctx.problems.at(pos, "give either `rules_from` or `rate_hz`, `derive`, `rules` and `exclusive`, not both");
        return None;
    }
    let (file, id) = match from.split_once('#') {
        Some((f, id)) => (f, Some(id)),
        None => (from.as_str(), None),
    };
    let path = ctx.resolve(Path::new(file));
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) => {
            ctx.problems.at(pos, format!("`rules_from`: cannot read `{}`: {e}", path.display()));
            return None;
        }
    };
    let doc = match crate::config::yaml::parse(&text) {
        Ok(Some(d)) => d,
        Ok(None) => Node { pos, kind: crate::config::yaml::NodeKind::Seq(Vec::new()) },
        Err(e) => {
            let at = format!("line {}, column {}", e.pos.line, e.pos.col);
            ctx.problems.at(pos, format!("`rules_from`: `{}` {at}: {}", path.display(), e.message));
            return None;
        }
    };
    let stages = doc.get("stages").and_then(|(_, s)| match &s.kind {
        crate::config::yaml::NodeKind::Seq(v) => Some(v.clone()),
        _ => None,
    });
    let found = stages.unwrap_or_default().into_iter().find(|s| {
        let field = |k: &str| s.get(k).and_then(|(_, v)| v.as_str().map(String::from));
        field("type").as_deref() == Some(KIND.name) && id.is_none_or(|id| field("id").as_deref() == Some(id))
    });
    match found {
        Some(s) => Some(Some((s, path))),
        None => {
            let which = id.map_or("an `events` stage".to_string(), |id| format!("an `events` stage `{id}`"));
            ctx.problems.at(pos, format!("`rules_from`: `{}` has no {which}", path.display()));
            None
        }
    }
}

/// What the rule expressions may name: the input's number and boolean columns, then the
/// derived signals.
struct Names {
    types: Vec<(String, Ty)>,
}

impl Names {
    fn ty(&self, name: &str) -> Option<Ty> {
        self.types.iter().find(|(n, _)| n == name).map(|(_, t)| *t)
    }

    fn compile(&self, text: &str) -> Result<expr::Expr, expr::ExprError> {
        let known: Vec<&str> = self.types.iter().map(|(n, _)| n.as_str()).collect();
        expr::compile(text, &|n| self.ty(n), &known)
    }

    fn compile_over_events(&self, text: &str) -> Result<expr::Expr, expr::ExprError> {
        let known: Vec<&str> = self.types.iter().map(|(n, _)| n.as_str()).collect();
        expr::compile_over_events(text, &|n| self.ty(n), &known)
    }
}

/// Compiles the rule set `spec` read from `rs` (a stage node) against `input`; problems are
/// recorded at the positions inside `rs`.
fn compile_rules(
    rs: &Node,
    spec: &EventsSpec,
    input: &SchemaRef,
    problems: &mut Problems,
) -> Option<(RuleSet, RuleSetSpec)> {
    let rate_hz = spec.rate_hz.unwrap_or(10.0);
    let mut ok = true;
    if !(rate_hz > 0.0 && rate_hz <= 1000.0) {
        problems.at(super::pos_of(rs, "rate_hz"), format!("`rate_hz` must be in (0, 1000], not {rate_hz}"));
        ok = false;
    }
    let mut names = Names {
        types: input.fields().iter().filter_map(|f| Some((f.name().clone(), Ty::of(f.data_type())?))).collect(),
    };
    // `derive` in file order (the map loses it).
    let order: Vec<(Pos, String)> = rs
        .get("derive")
        .and_then(|(_, d)| d.entries())
        .map(|e| e.iter().filter_map(|(k, v)| Some((v.pos, k.as_str()?.to_string()))).collect())
        .unwrap_or_default();
    let mut derive = Vec::new();
    for (pos, name) in &order {
        let text = &spec.derive[name];
        match names.compile(text) {
            Ok(e) => {
                if names.ty(name).is_some() {
                    problems.at(*pos, format!("derived signal `{name}`: the input already has a column `{name}`"));
                    ok = false;
                }
                names.types.push((name.clone(), e.ty()));
                derive.push((name.clone(), e));
            }
            Err(e) => {
                problems.at(*pos, format!("derived signal `{name}`: {e}"));
                ok = false;
            }
        }
    }
    let rule_nodes: Vec<Node> = match rs.get("rules").map(|(_, v)| &v.kind) {
        Some(crate::config::yaml::NodeKind::Seq(v)) => v.clone(),
        _ => Vec::new(),
    };
    if spec.rules.is_empty() {
        problems.at(super::pos_of(rs, "rules"), "an `events` stage needs `rules` (or `rules_from`)");
        return None;
    }
    let mut rules = Vec::new();
    for (r, node) in spec.rules.iter().zip(&rule_nodes) {
        match compile_rule(r, node, &names, problems) {
            Some(rule) => rules.push(rule),
            None => ok = false,
        }
    }
    let events: Vec<&str> = spec.rules.iter().map(|r| r.event.as_str()).collect();
    for (r, node) in spec.rules.iter().zip(&rule_nodes) {
        if events.iter().filter(|e| **e == r.event).count() > 1 {
            problems.at(node.pos, format!("two rules find `{}`: each event type has one rule", r.event));
            ok = false;
        }
        for u in &r.unless {
            if !events.contains(&u.as_str()) {
                problems.at(super::pos_of(node, "unless"), crate::config::unknown(u, "event in `unless`", &events));
                ok = false;
            }
        }
    }
    let exclusive = exclusive_groups(rs, spec, &events, problems);
    ok &= exclusive.is_some();
    let set = RuleSet { derive, rules, exclusive: exclusive.unwrap_or_default(), period_s: 1.0 / rate_hz };
    let order = order.into_iter().map(|(_, n)| (n.clone(), spec.derive[&n].clone())).collect();
    let exclusive = spec.exclusive.clone();
    ok.then(|| (set, RuleSetSpec { rate_hz, derive: order, rules: spec.rules.clone(), exclusive }))
}

/// The exclusive groups: each of two or more event types that rules find; `None` on a problem
/// (recorded).
fn exclusive_groups(rs: &Node, spec: &EventsSpec, events: &[&str], problems: &mut Problems) -> Option<Vec<Exclusive>> {
    let node = rs.get("exclusive").map(|(_, v)| v);
    let mut ok = true;
    for (name, members) in &spec.exclusive {
        let pos = node.and_then(|n| n.get(name)).map_or_else(|| super::pos_of(rs, "exclusive"), |(_, v)| v.pos);
        if members.len() < 2 {
            problems.at(pos, format!("exclusive group `{name}` needs two or more event types"));
            ok = false;
        }
        for m in members {
            if !events.contains(&m.as_str()) {
                problems.at(pos, format!("exclusive group `{name}`: {}", crate::config::unknown(m, "event", events)));
                ok = false;
            }
        }
    }
    let groups = spec.exclusive.iter().map(|(name, events)| Exclusive { name: name.clone(), events: events.clone() });
    ok.then(|| groups.collect())
}

fn compile_rule(r: &RuleSpec, node: &Node, names: &Names, problems: &mut Problems) -> Option<Rule> {
    let mut ok = true;
    // An expression of `key`: over instants, or over the whole event (`keep_if`, `score`).
    let mut one = |key: &str, text: &str, want: Ty| -> Option<expr::Expr> {
        let pos = super::pos_of(node, key);
        let compiled =
            if matches!(key, "keep_if" | "score") { names.compile_over_events(text) } else { names.compile(text) };
        let what = match compiled {
            Ok(e) if e.ty() == want => return Some(e),
            Ok(e) => format!("`{text}` is {}, where {want} is needed", e.ty()),
            Err(e) => e.to_string(),
        };
        problems.at(pos, format!("rule `{}`, `{key}`: {what}", r.event));
        ok = false;
        None
    };
    let enter = one("enter", &r.enter, Ty::Bool);
    let exit = r.exit.as_ref().map(|t| one("exit", t, Ty::Bool));
    let start_while = r.start_while.as_ref().map(|t| one("start_while", t, Ty::Bool));
    let ends_with = r.ends_with.as_ref().map(|t| one("ends_with", t, Ty::Bool));
    let keep_if = r.keep_if.as_ref().map(|t| one("keep_if", t, Ty::Bool));
    let score = r.score.as_ref().map(|t| one("score", t, Ty::Number));
    let peak = match &r.peak {
        Some(t) => one("peak", t, Ty::Number),
        // The first number the enter condition reads.
        None => enter.as_ref().and_then(|e| {
            let first = e.columns().into_iter().find(|c| names.ty(c) == Some(Ty::Number))?;
            names.compile(&first).ok()
        }),
    };
    for (key, x) in
        [("enter_for_s", r.enter_for_s), ("min_duration_s", r.min_duration_s), ("merge_gap_s", r.merge_gap_s)]
    {
        if !(x >= 0.0 && x.is_finite()) {
            problems.at(super::pos_of(node, key), format!("rule `{}`: `{key}` must be 0 or more, not {x}", r.event));
            ok = false;
        }
    }
    if !ok {
        return None;
    }
    Some(Rule {
        event: r.event.clone(),
        enter: enter?,
        exit: exit.flatten(),
        start_while: start_while.flatten(),
        ends_with: ends_with.flatten(),
        enter_for_s: r.enter_for_s,
        min_duration_s: r.min_duration_s,
        merge_gap_s: r.merge_gap_s,
        peak,
        peak_by: r.peak_by,
        unless: r.unless.clone(),
        keep_if: keep_if.flatten(),
        score: score.flatten(),
    })
}

/// Compiles a rule set from another file, its problems reported at `rules_from` with the
/// file's line and column.
fn compile_elsewhere(
    rs: &Node,
    file: &Path,
    at: Pos,
    input: &SchemaRef,
    ctx: &mut Ctx<'_>,
) -> Option<(RuleSet, RuleSetSpec)> {
    let mut theirs = Problems::default();
    let compiled = stage_config(rs, &mut theirs).and_then(|spec| compile_rules(rs, &spec, input, &mut theirs));
    for d in theirs.items {
        let pos = d.pos.map(|p| format!(" line {}, column {}", p.line, p.col)).unwrap_or_default();
        ctx.problems.at(at, format!("`rules_from` `{}`{pos}: {}", file.display(), d.message));
    }
    compiled
}

fn parse(node: &Node, ctx: &mut Ctx<'_>, inputs: &[&Port]) -> Option<Arc<dyn Stage>> {
    let spec: EventsSpec = stage_config(node, ctx.problems)?;
    let input = inputs.first()?;
    let compiled = match rule_set_node(node, &spec, ctx)? {
        Some((rs, f)) => compile_elsewhere(&rs, &f, super::pos_of(node, "rules_from"), &input.schema, ctx),
        None => compile_rules(node, &spec, &input.schema, ctx.problems),
    };
    let layout = columns(node, &spec, input, ctx);
    let (set, set_spec) = compiled?;
    let mut layout = layout?;
    // The input columns the rules read, in order of first use.
    let derived: Vec<&str> = set.derive.iter().map(|(n, _)| n.as_str()).collect();
    let mut used: Vec<String> = Vec::new();
    let exprs = set.derive.iter().map(|(_, e)| e).chain(set.rules.iter().flat_map(|r| {
        [
            Some(&r.enter),
            r.exit.as_ref(),
            r.start_while.as_ref(),
            r.ends_with.as_ref(),
            r.peak.as_ref(),
            r.keep_if.as_ref(),
            r.score.as_ref(),
        ]
        .into_iter()
        .flatten()
    }));
    for e in exprs {
        for c in e.columns() {
            if !derived.contains(&c.as_str()) && !used.contains(&c) {
                used.push(c);
            }
        }
    }
    layout.signals = signals(&used, &input.schema);
    if spec.max_gap_s.is_some_and(|g| !super::positive(g)) || !super::positive(spec.segment_gap_s) {
        ctx.problems.at(node.pos, "`max_gap_s` and `segment_gap_s` must be above 0");
        return None;
    }
    let hash = digest(
        &serde_json::to_string(&(&set_spec, spec.gap_periods, spec.max_gap_s, spec.segment_gap_s)).expect("json"),
    );
    Some(Arc::new(Events {
        ports: [
            Port::new("events", TableKind::Events, events_schema()),
            Port::new("observed", TableKind::EventSpans, event_spans_schema()),
        ],
        resampler: Resampler {
            period_ns: (1e9 / set_spec.rate_hz).round() as i64,
            gap_periods: spec.gap_periods,
            max_gap_ns: spec.max_gap_s.map(|s| (s * 1e9).round() as i64),
            segment_gap_ns: (spec.segment_gap_s * 1e9).round() as i64,
        },
        rules: Arc::new(set),
        layout,
        hash: hash.into(),
    }))
}

/// Where a row's parts are in the input.
#[derive(Debug, Clone)]
struct Layout {
    time: String,
    group_by: Option<String>,
    source: String,
    clip: bool,
    augmentation: bool,
    signals: Vec<Signal>,
}

fn columns(node: &Node, spec: &EventsSpec, input: &Port, ctx: &mut Ctx<'_>) -> Option<Layout> {
    let schema = &input.schema;
    let has = |c: &str| schema.field_with_name(c).ok().map(|f| f.data_type().clone());
    let time = spec.time.clone().unwrap_or_else(|| if has("can_time").is_some() { "can_time" } else { "time" }.into());
    let mut ok = true;
    match has(&time) {
        Some(DataType::Timestamp(TimeUnit::Nanosecond, _) | DataType::Int64) => {}
        other => {
            let what = other.map_or("does not exist".to_string(), |t| format!("is {t}"));
            ctx.problems.at(
                super::pos_of(node, "time"),
                format!("time column `{time}` of input `{}` {what}: it must be a ns timestamp or int64", input.name),
            );
            ok = false;
        }
    }
    if let Some(g) = &spec.group_by
        && has(g) != Some(DataType::Utf8)
    {
        ctx.problems.at(
            super::pos_of(node, "group_by"),
            format!("`group_by`: input `{}` has no string column `{g}`", input.name),
        );
        ok = false;
    }
    ok.then(|| Layout {
        time,
        group_by: spec.group_by.clone(),
        source: spec.source.clone().unwrap_or_else(|| "ground_truth".into()),
        clip: has("clip_id") == Some(DataType::Utf8),
        augmentation: has("augmentation") == Some(DataType::Utf8),
        signals: Vec::new(),
    })
}

/// The signals of `used` columns; a lead car's distance and relative speed exist only while
/// `lead_present` (added when the input has it).
fn signals(used: &[String], schema: &SchemaRef) -> Vec<Signal> {
    let ty = |c: &str| schema.field_with_name(c).ok().and_then(|f| Ty::of(f.data_type()));
    let mut names: Vec<String> = used.to_vec();
    let lead_only = ["lead_distance_m", "lead_rel_speed_kmh"];
    if names.iter().any(|n| lead_only.contains(&n.as_str()))
        && ty("lead_present") == Some(Ty::Bool)
        && !names.iter().any(|n| n == "lead_present")
    {
        names.push("lead_present".into());
    }
    let present = names.iter().position(|n| n == "lead_present");
    names
        .iter()
        .map(|n| Signal {
            name: n.clone(),
            ty: ty(n).unwrap_or(Ty::Number),
            only_while: present.filter(|_| lead_only.contains(&n.as_str())),
        })
        .collect()
}

/// The validated stage.
#[derive(Debug)]
pub struct Events {
    ports: [Port; 2],
    resampler: Resampler,
    rules: Arc<RuleSet>,
    layout: Layout,
    hash: Arc<str>,
}

impl Stage for Events {
    fn outputs(&self) -> &[Port] {
        &self.ports
    }

    fn report(&self, c: &StageCounts<'_>) -> Report {
        let mut r = super::filtered_report(c);
        let per: serde_json::Map<String, serde_json::Value> =
            c.by(&EVENTS).map(|(e, n)| (e.to_string(), n.into())).collect();
        if !per.is_empty() {
            let list: Vec<String> = per.iter().map(|(e, n)| format!("{e} {n}")).collect();
            r.line(format!("events:      {}: {}", c.stage(), list.join(", ")));
        }
        let mut by_stage = serde_json::Map::new();
        if !per.is_empty() {
            by_stage.insert(c.stage().to_string(), per.into());
        }
        r.field("events", by_stage);
        r
    }

    fn instantiate(&self, _worker: &WorkerCtx) -> Instance {
        Instance::Operator(Box::new(EventsOp {
            resampler: self.resampler,
            rules: self.rules.clone(),
            layout: self.layout.clone(),
            hash: self.hash.clone(),
            drives: HashMap::new(),
        }))
    }
}

/// A drive's rows so far, per source.
#[derive(Default)]
struct DriveRows {
    sources: BTreeMap<String, Samples>,
    clips: Vec<String>,
    clip_index: HashMap<String, u32>,
    augmented: i64,
}

struct EventsOp {
    resampler: Resampler,
    rules: Arc<RuleSet>,
    layout: Layout,
    hash: Arc<str>,
    drives: HashMap<u64, DriveRows>,
}

impl EventsOp {
    /// The time column as ns.
    fn times(&self, batch: &RecordBatch) -> Vec<Option<i64>> {
        let Some(c) = batch.column_by_name(&self.layout.time) else { return vec![None; batch.num_rows()] };
        match c.data_type() {
            DataType::Int64 => c.as_primitive::<Int64Type>().iter().collect(),
            _ => c.as_primitive::<TimestampNanosecondType>().iter().collect(),
        }
    }

    fn emit(
        &self,
        drive: &DriveCtx,
        source: &str,
        samples: &Samples,
        clips: &[String],
        found: &[Found],
        out: &mut Out,
    ) {
        let rules = &self.rules.rules;
        let n = found.len();
        let ts = |f: &dyn Fn(&Found) -> i64| -> ArrayRef {
            Arc::new(TimestampNanosecondArray::from_iter_values(found.iter().map(f)).with_timezone("UTC"))
        };
        let mut suppressed = ListBuilder::new(StringBuilder::new());
        for f in found {
            for (rule, _) in &f.suppressed {
                suppressed.values().append_value(&rules[*rule].event);
            }
            suppressed.append(true);
        }
        let mut list = ListBuilder::new(StringBuilder::new());
        for f in found {
            if self.layout.clip {
                for c in samples.clips_between(f.start, f.end) {
                    list.values().append_value(&clips[c as usize]);
                }
                list.append(true);
            } else {
                list.append_null();
            }
        }
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(found.iter().map(|f| &rules[f.rule].event))),
            ts(&|f| f.start),
            ts(&|f| f.end),
            Arc::new(Float64Array::from_iter_values(found.iter().map(|f| (f.end - f.start) as f64 / 1e9))),
            Arc::new(found.iter().map(|f| f.peak).collect::<Float64Array>()),
            Arc::new(found.iter().map(|f| rules[f.rule].peak.as_ref().map(|p| p.to_string())).collect::<StringArray>()),
            Arc::new(StringArray::from(vec![source; n])),
            Arc::new(StringArray::from(vec![&*self.hash; n])),
            Arc::new(BooleanArray::from(found.iter().map(|f| f.open_start).collect::<Vec<_>>())),
            Arc::new(BooleanArray::from(found.iter().map(|f| f.open_end).collect::<Vec<_>>())),
            Arc::new(list.finish()),
            Arc::new(found.iter().map(|f| f.score).collect::<Float64Array>()),
            Arc::new(UInt32Array::from_iter_values(found.iter().map(|f| f.suppressed.len() as u32))),
            Arc::new(suppressed.finish()),
            Arc::new(
                found
                    .iter()
                    .map(|f| f.suppressed.iter().filter_map(|s| s.1).reduce(f64::max))
                    .collect::<Float64Array>(),
            ),
            Arc::new(BooleanArray::from(vec![false; n])),
        ];
        match RecordBatch::try_new(events_schema(), cols) {
            Ok(b) => out.batch(0, b),
            Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("events table: {e}"))),
        }
        for f in found {
            out.count_in(&EVENTS, &[&rules[f.rule].event], 1);
        }
    }
}

/// A source's observed spans as a batch.
fn spans_batch(source: &str, spans: &[(i64, i64)]) -> RecordBatch {
    let ts = |v: Vec<i64>| Arc::new(TimestampNanosecondArray::from(v).with_timezone("UTC")) as ArrayRef;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![source; spans.len()])),
        ts(spans.iter().map(|s| s.0).collect()),
        ts(spans.iter().map(|s| s.1).collect()),
    ];
    RecordBatch::try_new(event_spans_schema(), cols).expect("spans schema")
}

impl Operator for EventsOp {
    fn on_batch(&mut self, drive: &DriveCtx, _input: usize, batch: &RecordBatch, _out: &mut Out) {
        let times = self.times(batch);
        let values: Vec<Option<Float64Array>> = self
            .layout
            .signals
            .iter()
            .map(|s| {
                let c = batch.column_by_name(&s.name)?;
                arrow::compute::cast(c, &DataType::Float64).ok().map(|a| a.as_primitive::<Float64Type>().clone())
            })
            .collect();
        let strings =
            |name: Option<&str>| name.and_then(|n| batch.column_by_name(n)).map(|c| c.as_string::<i32>().clone());
        let group = strings(self.layout.group_by.as_deref());
        let clip = strings(self.layout.clip.then_some("clip_id"));
        let aug = strings(self.layout.augmentation.then_some("augmentation"));
        let d = self.drives.entry(drive.seq).or_default();
        let nsig = self.layout.signals.len();
        for (i, t) in times.iter().enumerate() {
            let Some(t) = *t else { continue };
            if aug.as_ref().is_some_and(|a| a.is_valid(i)) {
                d.augmented += 1;
                continue;
            }
            let source = match &group {
                Some(g) if g.is_valid(i) => g.value(i),
                Some(_) => continue,
                None => self.layout.source.as_str(),
            };
            let clip = clip.as_ref().filter(|c| c.is_valid(i)).map(|c| {
                let name = c.value(i);
                let next = d.clips.len() as u32;
                *d.clip_index.entry(name.to_string()).or_insert_with(|| {
                    d.clips.push(name.to_string());
                    next
                })
            });
            if !d.sources.contains_key(source) {
                d.sources.insert(source.to_string(), Samples::new(nsig));
            }
            let s = d.sources.get_mut(source).expect("inserted");
            s.t.push(t);
            for (k, v) in values.iter().enumerate() {
                s.values[k].push(v.as_ref().filter(|a| a.is_valid(i)).map(|a| a.value(i)));
            }
            if self.layout.clip {
                s.clip.push(clip);
            }
        }
    }

    fn on_drive_end(&mut self, drive: &DriveCtx, out: &mut Out) {
        let Some(mut d) = self.drives.remove(&drive.seq) else { return };
        if d.augmented > 0 {
            // Augmented copies are not drives' events: left out, and counted in `filtered:`.
            out.count(&super::FILTERED, d.augmented);
        }
        for (source, samples) in &mut d.sources {
            samples.sort();
            let segments = self.resampler.segments(samples, &self.layout.signals);
            let spans: Vec<(i64, i64)> = segments.iter().flat_map(|s| s.observed(&self.layout.signals)).collect();
            out.batch(1, spans_batch(source, &spans));
            match self.rules.detect(&segments) {
                Ok(mut found) => {
                    found.sort_by_key(|f| (f.start, f.rule));
                    self.emit(drive, source, samples, &d.clips, &found, out);
                }
                Err(e) => out.issue(Issue::new(drive, Reason::StageFailed, format!("source `{source}`: {e}"))),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::harness::Harness;

    fn stage(yaml: &str, input: SchemaRef) -> (Option<Arc<dyn Stage>>, Vec<String>) {
        let node = crate::config::yaml::parse(yaml).unwrap().unwrap();
        let port = Port::new("kinematics", TableKind::Kinematics, input);
        let dir = std::env::temp_dir();
        crate::config::with_test_ctx(serde_json::json!({"path": "."}), &dir, |ctx| parse(&node, ctx, &[&port]))
    }

    const RULES: &str = "id: ev\ntype: events\nderive:\n  accel: derivative(speed_kmh) / 3.6\nrules:\n  - event: stop\n    enter: speed_kmh < 1\n    exit: speed_kmh > 1 AND accel < 0.2\n    start_while: accel < -0.2\n    peak: speed_kmh\n    peak_by: min\n  - event: lead_car\n    enter: lead_present AND lead_distance_m < 40\n";

    fn kinematics(n: usize, speed: &dyn Fn(f64) -> f64) -> RecordBatch {
        let t: Vec<i64> = (0..n as i64).map(|i| 5_000_000_000 + i * 50_000_000).collect();
        let s = |i: usize| i as f64 * 0.05;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(TimestampNanosecondArray::from(t).with_timezone("UTC")),
            Arc::new(arrow::array::UInt8Array::from(vec![0u8; n])),
            Arc::new(Float64Array::from_iter_values((0..n).map(|i| speed(s(i))))),
            Arc::new(Float64Array::from(vec![0.0; n])),
            Arc::new(BooleanArray::from((0..n).map(|i| s(i) > 2.0 && s(i) < 4.0).collect::<Vec<_>>())),
            Arc::new((0..n).map(|i| (s(i) > 2.0 && s(i) < 4.0).then_some(30.0)).collect::<Float64Array>()),
            Arc::new(Float64Array::from(vec![None; n])),
        ];
        RecordBatch::try_new(crate::can::kinematics::kinematics_schema(), cols).unwrap()
    }

    #[test]
    fn events_cross_batches_and_come_out_at_the_drive_end() {
        let (s, problems) = stage(RULES, crate::can::kinematics::kinematics_schema());
        assert!(problems.is_empty(), "{problems:?}");
        // 36 km/h, braking from 1 s at 2 m/s^2 to rest at 6 s, away at 8 s back to 36 km/h at 13 s.
        let v = |t: f64| {
            3.6 * match t {
                t if t < 1.0 => 10.0,
                t if t < 6.0 => 10.0 - 2.0 * (t - 1.0),
                t if t < 8.0 => 0.0,
                t if t < 13.0 => 2.0 * (t - 8.0),
                _ => 10.0,
            }
        };
        let all = kinematics(300, &v);
        let drive = DriveCtx::new(0, "d", ".");
        let batches: Vec<(usize, RecordBatch)> = (0..3).map(|k| (0, all.slice(k * 100, 100))).collect();
        let out = Harness::new(s.unwrap().as_ref()).drive(&drive, &batches);
        assert_eq!(out.batches.len(), 2, "{:?}", out.issues);
        let spans = &out.batches[0].1;
        assert_eq!(spans.num_rows(), 1, "one observed span");
        let b = &out.batches[1].1;
        let ev: Vec<&str> = b.column(0).as_string::<i32>().iter().flatten().collect();
        assert_eq!(ev, ["stop", "lead_car"]);
        let start = b.column(1).as_primitive::<TimestampNanosecondType>();
        let end = b.column(2).as_primitive::<TimestampNanosecondType>();
        let s = |ns: i64| (ns - 5_000_000_000) as f64 / 1e9;
        assert!((s(start.value(0)) - 1.0).abs() <= 0.1 && (s(end.value(0)) - 13.0).abs() <= 0.15, "{b:?}");
        // The lead car from 2 s to 4 s (held between 20 Hz samples).
        assert!((s(start.value(1)) - 2.05).abs() <= 0.1 && (s(end.value(1)) - 4.0).abs() <= 0.1, "{b:?}");
        assert_eq!(b.column(4).as_primitive::<Float64Type>().value(0), 0.0);
        assert_eq!(b.column(6).as_string::<i32>().value(0), "ground_truth");
        assert!(b.column(10).is_null(0), "no clips in the input");
        let suppressed = b.column_by_name("suppressed").unwrap().as_primitive::<arrow::datatypes::UInt32Type>();
        assert_eq!(suppressed.values().to_vec(), [0, 0], "no exclusive groups");
    }

    #[test]
    fn bad_rules_are_refused_with_the_rule_and_the_position() {
        let schema = crate::can::kinematics::kinematics_schema();
        let bad = RULES.replace("enter: speed_kmh < 1", "enter: speed_kmh < 1 AND yaw_rate > 3");
        let (s, problems) = stage(&bad, schema.clone());
        assert!(s.is_none());
        let p = problems.join("\n");
        assert!(p.contains("rule `stop`, `enter`: unknown column `yaw_rate`, did you mean `yaw_rate_dps`?"), "{p}");
        assert!(p.contains("at column 19 of the expression"), "{p}");
        let bad = RULES.replace("peak: speed_kmh\n", "peak: speed_kmh > 2\n");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("rule `stop`, `peak`: `speed_kmh > 2` is a boolean, where a number is needed"), "{p}");
        let bad = RULES.replace("derivative(speed_kmh) / 3.6", "rolling_max(speed_kmh) / 3.6");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("derived signal `accel`: `rolling_max` takes 2 arguments"), "{p}");
        let bad = RULES.replace("    peak_by: min\n", "    peak_by: min\n    unless: [stopp]\n");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("did you mean `stop`"), "{p}");
        let bad = RULES.replace("enter: lead_present AND", "enter: sqrt(lead_distance_m) > 1 AND");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("rule `lead_car`, `enter`: unknown function `sqrt`"), "{p}");
        // Over the whole event, every signal goes through an aggregate.
        let bad = RULES.replace("    peak_by: min\n", "    peak_by: min\n    keep_if: speed_kmh < 1\n");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("rule `stop`, `keep_if`: `speed_kmh` changes over the event: read it through"), "{p}");
        let bad = RULES.replace("    peak_by: min\n", "    peak_by: min\n    score: event_max(speed_kmh) > 1\n");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("rule `stop`, `score`: `event_max(speed_kmh) > 1` is a boolean, where a number"), "{p}");
        let bad = RULES.replace("id: ev\n", "id: ev\nexclusive:\n  at_once: [stop, lead_cars]\n  alone: [stop]\n");
        let p = stage(&bad, schema.clone()).1.join("\n");
        assert!(p.contains("exclusive group `alone` needs two or more event types"), "{p}");
        assert!(p.contains("exclusive group `at_once`: unknown event `lead_cars`, did you mean `lead_car`"), "{p}");
        let good = RULES.replace("id: ev\n", "id: ev\nexclusive:\n  at_once: [stop, lead_car]\n");
        assert!(stage(&good, schema).1.is_empty());
    }

    #[test]
    fn an_event_across_two_clips_is_one_event_in_both_and_augmented_copies_are_left_out() {
        use arrow::datatypes::{Field, Schema};
        let schema = Arc::new(Schema::new(vec![
            Field::new("can_time", crate::can::time_type(), true),
            Field::new("speed_kmh", DataType::Float64, true),
            Field::new("yaw_rate_dps", DataType::Float64, true),
            Field::new("lead_present", DataType::Boolean, true),
            Field::new("lead_distance_m", DataType::Float64, true),
            Field::new("clip_id", DataType::Utf8, false),
            Field::new("augmentation", DataType::Utf8, true),
        ]));
        let rules = RULES.replace("id: ev\ntype: events\n", "id: ev\ntype: events\ntime: can_time\n");
        let (s, problems) = stage(&rules, schema.clone());
        assert!(problems.is_empty(), "{problems:?}");
        // 5 fps, 20 s in two 10 s clips; at rest from 8 s to 12 s; each clip also flipped.
        let clip = |name: &str, from: usize, aug: Option<&str>| {
            let t: Vec<i64> = (from..from + 50).map(|i| i as i64 * 200_000_000).collect();
            let v: Vec<f64> =
                t.iter().map(|&t| if (8e9 as i64..12e9 as i64).contains(&t) { 0.0 } else { 30.0 }).collect();
            let n = t.len();
            let cols: Vec<ArrayRef> = vec![
                Arc::new(TimestampNanosecondArray::from(t).with_timezone("UTC")),
                Arc::new(Float64Array::from(v)),
                Arc::new(Float64Array::from(vec![0.0; n])),
                Arc::new(BooleanArray::from(vec![false; n])),
                Arc::new(Float64Array::from(vec![None; n])),
                Arc::new(StringArray::from(vec![name; n])),
                Arc::new(StringArray::from(vec![aug; n])),
            ];
            (0, RecordBatch::try_new(schema.clone(), cols).unwrap())
        };
        let batches = [
            clip("a", 0, None),
            clip("a_flip", 0, Some("flip")),
            clip("b", 50, None),
            clip("b_flip", 50, Some("flip")),
        ];
        let out = Harness::new(s.unwrap().as_ref()).drive(&DriveCtx::new(0, "d", "."), &batches);
        let b = &out.batches.iter().find(|(p, _)| *p == 0).unwrap().1;
        assert_eq!(b.num_rows(), 1, "one stop");
        let clips = b.column(10).as_list::<i32>().value(0);
        let clips: Vec<&str> = clips.as_string::<i32>().iter().flatten().collect();
        assert_eq!(clips, ["a", "b"]);
        assert_eq!(crate::stage::harness::stat(&out, &crate::stages::FILTERED), 100, "the flipped copies' rows");
    }
}
