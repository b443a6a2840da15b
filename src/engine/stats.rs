//! Dataset statistics kept by differential dataflow. Each committed drive contributes one
//! [`Part`] per statistic key (`stats::drive_stats`, stored in its manifest entry). The
//! collection of `(key, (drive, part))` is loaded as it was when the run started (time 0), then
//! moved to what the run left (time 1) by differences only: a redone drive retracts its old
//! part and adds its new one, a removed drive retracts its part, a new drive adds one. A
//! `reduce` per key merges the parts present; only keys whose parts changed are recomputed at
//! time 1, and their number is reported.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::rc::Rc;

use differential_dataflow::input::Input;
use timely::dataflow::operators::Inspect;
use timely::dataflow::operators::Probe;

use crate::domain::stats::{Key, Part};

/// Each drive's statistic parts.
pub type DriveParts = BTreeMap<String, Vec<(Key, Part)>>;

/// An update of the merged statistics: (key, part), time, difference.
type Update = ((Key, Part), u32, isize);

/// The statistics after the run (every key with its merged part, in key order) and the number
/// of keys whose statistics changed from `before` to `after`.
pub fn maintain(before: DriveParts, after: DriveParts) -> (Vec<(Key, Part)>, usize) {
    timely::execute_directly(move |worker| {
        let updates: Rc<RefCell<Vec<Update>>> = Rc::default();
        let seen = updates.clone();
        let (mut input, probe) = worker.dataflow::<u32, _, _>(|scope| {
            let (input, parts) = scope.new_collection::<(Key, (String, Part)), isize>();
            let probe = parts
                .reduce(|_key: &Key, vals: &[(&(String, Part), isize)], out: &mut Vec<(Part, isize)>| {
                    let mut total: Option<Part> = None;
                    for ((_, part), n) in vals {
                        debug_assert_eq!(*n, 1, "one part per drive and key");
                        match total.as_mut() {
                            None => total = Some(part.clone()),
                            Some(t) => t.merge(part),
                        }
                    }
                    out.extend(total.map(|t| (t, 1)));
                })
                .inner
                .inspect(move |(kv, t, d): &Update| seen.borrow_mut().push((kv.clone(), *t, *d)))
                .probe()
                .0;
            (input, probe)
        });
        for (drive, parts) in &before {
            for (k, p) in parts {
                input.insert((k.clone(), (drive.clone(), p.clone())));
            }
        }
        input.advance_to(1);
        input.flush();
        worker.step_while(|| probe.less_than(&1));
        // The run's differences.
        let drives: std::collections::BTreeSet<&String> = before.keys().chain(after.keys()).collect();
        for drive in drives {
            let (old, new) = (before.get(drive), after.get(drive));
            if old == new {
                continue;
            }
            for (k, p) in old.into_iter().flatten() {
                input.remove((k.clone(), (drive.clone(), p.clone())));
            }
            for (k, p) in new.into_iter().flatten() {
                input.insert((k.clone(), (drive.clone(), p.clone())));
            }
        }
        input.advance_to(2);
        input.flush();
        worker.step_while(|| probe.less_than(&2));
        let updates = updates.borrow();
        let changed: std::collections::BTreeSet<&Key> = updates.iter().filter(|u| u.1 == 1).map(|u| &u.0.0).collect();
        let mut net: BTreeMap<(Key, Part), isize> = BTreeMap::new();
        for (kv, _, d) in updates.iter() {
            *net.entry(kv.clone()).or_default() += d;
        }
        let rows: Vec<(Key, Part)> = net.into_iter().filter(|(_, n)| *n > 0).map(|(kv, _)| kv).collect();
        (rows, changed.len())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn part(xs: &[f64]) -> Part {
        let mut p = Part::empty(0);
        for x in xs {
            p.add(*x, None);
        }
        p
    }

    fn key(label: &str) -> Key {
        Key { table: "t".into(), group: "all".into(), label: label.into() }
    }

    #[test]
    fn statistics_follow_added_redone_and_removed_drives() {
        let before: DriveParts = [
            ("a".to_string(), vec![(key("x"), part(&[1.0, 2.0])), (key("y"), part(&[5.0]))]),
            ("b".to_string(), vec![(key("x"), part(&[10.0]))]),
            ("c".to_string(), vec![(key("x"), part(&[100.0]))]),
        ]
        .into();
        // b redone with other values, c removed, d added; a unchanged.
        let mut after = before.clone();
        after.insert("b".into(), vec![(key("x"), part(&[20.0]))]);
        after.remove("c");
        after.insert("d".into(), vec![(key("z"), part(&[7.0]))]);
        let (rows, changed) = maintain(before, after);
        let x = &rows.iter().find(|(k, _)| k.label == "x").unwrap().1;
        assert_eq!(x.count, 3);
        assert_eq!(x.moments().0, (1.0 + 2.0 + 20.0) / 3.0);
        assert_eq!(x.moments().3, 20.0);
        assert_eq!(rows.iter().map(|(k, _)| k.label.as_str()).collect::<Vec<_>>(), vec!["x", "y", "z"]);
        assert_eq!(changed, 2, "x and z changed, y did not");
    }
}
