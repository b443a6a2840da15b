//! A YAML tree that remembers where every node was written, so that every problem found later
//! (unknown keys, bad values, missing files) can be reported with its line and column.

use std::collections::HashMap;
use std::fmt;

use yaml_rust2::parser::{Event, MarkedEventReceiver, Parser};
use yaml_rust2::scanner::{Marker, TScalarStyle};

/// A 1-based line and column in the pipeline file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Pos {
    /// Line, from 1.
    pub line: usize,
    /// Column, from 1.
    pub col: usize,
}

impl fmt::Display for Pos {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.line, self.col)
    }
}

impl From<Marker> for Pos {
    fn from(m: Marker) -> Self {
        // yaml-rust2 counts columns from 0.
        Pos { line: m.line(), col: m.col() + 1 }
    }
}

/// A YAML node with its position.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Where the node starts.
    pub pos: Pos,
    /// What it is.
    pub kind: NodeKind,
}

/// The shape of a node.
#[derive(Debug, Clone, PartialEq)]
pub enum NodeKind {
    /// A scalar; `plain` is false for quoted scalars, which are always strings.
    Scalar {
        /// The text.
        value: String,
        /// Unquoted.
        plain: bool,
    },
    /// A sequence.
    Seq(Vec<Node>),
    /// A mapping, in file order.
    Map(Vec<(Node, Node)>),
}

impl Node {
    /// The scalar text, if this is a scalar.
    pub fn as_str(&self) -> Option<&str> {
        match &self.kind {
            NodeKind::Scalar { value, .. } => Some(value),
            _ => None,
        }
    }

    /// Whether this is a null (`~`, `null`, or empty plain scalar).
    pub fn is_null(&self) -> bool {
        matches!(&self.kind, NodeKind::Scalar { value, plain: true } if matches!(value.as_str(), "" | "~" | "null" | "Null" | "NULL"))
    }

    /// Entries of a mapping.
    pub fn entries(&self) -> Option<&[(Node, Node)]> {
        match &self.kind {
            NodeKind::Map(m) => Some(m),
            _ => None,
        }
    }

    /// The value under `key` in a mapping, with the key node.
    pub fn get(&self, key: &str) -> Option<(&Node, &Node)> {
        self.entries()?.iter().find(|(k, _)| k.as_str() == Some(key)).map(|(k, v)| (k, v))
    }

    /// A word for the node's shape, for messages.
    pub fn shape(&self) -> &'static str {
        match &self.kind {
            NodeKind::Scalar { .. } if self.is_null() => "nothing",
            NodeKind::Scalar { .. } => "a scalar",
            NodeKind::Seq(_) => "a list",
            NodeKind::Map(_) => "a mapping",
        }
    }
}

/// A YAML syntax error.
#[derive(Debug, Clone)]
pub struct SyntaxError {
    /// Where.
    pub pos: Pos,
    /// What.
    pub message: String,
}

/// Parses one YAML document into a marked tree. Anchors and aliases are resolved.
pub fn parse(text: &str) -> Result<Option<Node>, SyntaxError> {
    let mut b = Builder::default();
    let mut parser = Parser::new_from_str(text);
    parser.load(&mut b, false).map_err(|e| SyntaxError { pos: (*e.marker()).into(), message: e.info().to_string() })?;
    if let Some(e) = b.error {
        return Err(e);
    }
    Ok(b.root)
}

#[derive(Default)]
struct Builder {
    stack: Vec<(Node, Option<Node>, usize)>,
    anchors: HashMap<usize, Node>,
    root: Option<Node>,
    error: Option<SyntaxError>,
}

impl Builder {
    fn push_value(&mut self, node: Node, anchor: usize) {
        if anchor > 0 {
            self.anchors.insert(anchor, node.clone());
        }
        match self.stack.last_mut() {
            None => self.root = Some(node),
            Some((parent, pending_key, _)) => match &mut parent.kind {
                NodeKind::Seq(items) => items.push(node),
                NodeKind::Map(entries) => match pending_key.take() {
                    None => *pending_key = Some(node),
                    Some(k) => entries.push((k, node)),
                },
                NodeKind::Scalar { .. } => unreachable!("scalars have no children"),
            },
        }
    }
}

impl MarkedEventReceiver for Builder {
    fn on_event(&mut self, ev: Event, mark: Marker) {
        let pos = Pos::from(mark);
        match ev {
            Event::Scalar(value, style, anchor, _) => {
                let plain = style == TScalarStyle::Plain;
                self.push_value(Node { pos, kind: NodeKind::Scalar { value, plain } }, anchor);
            }
            Event::SequenceStart(anchor, _) => {
                self.stack.push((Node { pos, kind: NodeKind::Seq(Vec::new()) }, None, anchor))
            }
            Event::MappingStart(anchor, _) => {
                self.stack.push((Node { pos, kind: NodeKind::Map(Vec::new()) }, None, anchor))
            }
            Event::SequenceEnd | Event::MappingEnd => {
                if let Some((node, _, anchor)) = self.stack.pop() {
                    self.push_value(node, anchor);
                }
            }
            Event::Alias(id) => match self.anchors.get(&id).cloned() {
                Some(mut n) => {
                    n.pos = pos;
                    self.push_value(n, 0);
                }
                None => {
                    self.error.get_or_insert(SyntaxError { pos, message: "alias to an unknown anchor".into() });
                }
            },
            _ => {}
        }
    }
}

/// Expands `${VAR}` and `${VAR:-default}` in every scalar, using `lookup`. Returns the names of
/// variables that were unset and had no default, with their positions.
pub fn expand_env(node: &mut Node, lookup: &dyn Fn(&str) -> Option<String>, missing: &mut Vec<(Pos, String)>) {
    match &mut node.kind {
        NodeKind::Scalar { value, .. } => {
            if value.contains("${") {
                let mut out = String::with_capacity(value.len());
                let mut rest = value.as_str();
                while let Some(start) = rest.find("${") {
                    out.push_str(&rest[..start]);
                    let after = &rest[start + 2..];
                    match after.find('}') {
                        Some(end) => {
                            let expr = &after[..end];
                            let (name, default) = match expr.split_once(":-") {
                                Some((n, d)) => (n, Some(d)),
                                None => (expr, None),
                            };
                            match lookup(name).filter(|v| !(v.is_empty() && default.is_some())) {
                                Some(v) => out.push_str(&v),
                                None => match default {
                                    Some(d) => out.push_str(d),
                                    None => missing.push((node.pos, name.to_string())),
                                },
                            }
                            rest = &after[end + 1..];
                        }
                        None => {
                            out.push_str(&rest[start..]);
                            rest = "";
                        }
                    }
                }
                out.push_str(rest);
                *value = out;
            }
        }
        NodeKind::Seq(items) => items.iter_mut().for_each(|n| expand_env(n, lookup, missing)),
        NodeKind::Map(entries) => entries.iter_mut().for_each(|(_, v)| expand_env(v, lookup, missing)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_are_one_based() {
        let n = parse("a: 1\nb:\n  - x\n  - {c: 2}\n").unwrap().unwrap();
        let (k, v) = n.get("b").unwrap();
        assert_eq!(k.pos, Pos { line: 2, col: 1 });
        let NodeKind::Seq(items) = &v.kind else { panic!() };
        assert_eq!(items[0].pos, Pos { line: 3, col: 5 });
    }

    #[test]
    fn env_expansion() {
        let mut n = parse("a: ${HOME_X}/d\nb: ${NOPE:-fallback}\nc: ${NOPE}\n").unwrap().unwrap();
        let mut missing = Vec::new();
        expand_env(&mut n, &|k| (k == "HOME_X").then(|| "/h".to_string()), &mut missing);
        assert_eq!(n.get("a").unwrap().1.as_str(), Some("/h/d"));
        assert_eq!(n.get("b").unwrap().1.as_str(), Some("fallback"));
        assert_eq!(missing, vec![(Pos { line: 3, col: 4 }, "NOPE".to_string())]);
    }
}
