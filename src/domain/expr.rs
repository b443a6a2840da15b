//! Conditions over a table's columns in a small SQL-like syntax (`yaw_rate_dps > 8 AND
//! speed_kmh > 5`), for event rules: parsed by `sqlparser` (no hand-written parser), checked
//! against the columns a rule can see when the pipeline is validated (an unknown column, a type
//! error or an unknown function is refused with its position inside the expression), and
//! evaluated a whole batch at a time with arrow's compute kernels.
//!
//! What an expression may hold: column names; numbers, `TRUE`, `FALSE`, `NULL`; `+ - * /`,
//! unary `-`; `= <> != < <= > >=`; `AND OR NOT`; `IS [NOT] NULL`, `IS [NOT] TRUE / FALSE`;
//! `x [NOT] BETWEEN a AND b`; parentheses; and the functions `abs(x)`, `least(a, b)`,
//! `greatest(a, b)`. Numbers are float64 (integer and float32 columns are widened); logic is
//! SQL's three-valued one, so a comparison with a null is null, which a rule takes as false.
//!
//! On a regular time grid (what the `events` stage evaluates on, [`Expr::eval_on_grid`]) there
//! are window functions too, with windows in seconds:
//!
//! - `derivative(x)`: per second, from the instants on either side (one side at the ends and
//!   beside a null);
//!   `derivative(x, w)`: the slope across `w` seconds centred on the instant;
//! - `rolling_mean(x, w)`, `rolling_min(x, w)`, `rolling_max(x, w)`: over the trailing `w`
//!   seconds (nulls skipped; null where the window holds none);
//! - `integral(x, w)`: the sum of `x` times the grid period over the trailing `w` seconds
//!   (heading change in degrees from a yaw rate in degrees per second);
//! - `lag(x, w)` / `lead(x, w)`: the value `w` seconds before / after (null off the grid), of a
//!   number or a condition.
//!
//! The rolling functions and the integral of a condition are those of 0 / 1.

use std::fmt;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, Datum, Float64Array, RecordBatch, Scalar};
use arrow::compute::kernels::{boolean, cmp, numeric};
use arrow::datatypes::DataType;
use sqlparser::ast::{self, BinaryOperator, Spanned, UnaryOperator};
use sqlparser::dialect::GenericDialect;
use sqlparser::parser::Parser;

/// A value's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ty {
    /// float64 (any numeric column).
    Number,
    /// boolean.
    Bool,
}

impl Ty {
    /// The type a column of `dt` is read as, if an expression can use it.
    pub fn of(dt: &DataType) -> Option<Ty> {
        match dt {
            DataType::Boolean => Some(Ty::Bool),
            d if d.is_numeric() => Some(Ty::Number),
            _ => None,
        }
    }
}

impl fmt::Display for Ty {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Ty::Number => "a number",
            Ty::Bool => "a boolean",
        })
    }
}

/// Why an expression was refused, and where in it (1-based line and column of its text).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExprError {
    /// What is wrong.
    pub message: String,
    /// Line inside the expression.
    pub line: u64,
    /// Column inside the expression.
    pub column: u64,
}

impl fmt::Display for ExprError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (at column {} of the expression)", self.message, self.column)?;
        if self.line > 1 {
            write!(f, ", line {}", self.line)?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cmp {
    Eq,
    Ne,
    Lt,
    Le,
    Gt,
    Ge,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Arith {
    Add,
    Sub,
    Mul,
    Div,
}

/// A checked expression tree.
#[derive(Debug, Clone, PartialEq)]
enum Node {
    Column(String, Ty),
    Number(f64),
    Bool(Option<bool>),
    Null,
    Neg(Box<Node>),
    Not(Box<Node>),
    Arith(Arith, Box<Node>, Box<Node>),
    Cmp(Cmp, Box<Node>, Box<Node>),
    And(Box<Node>, Box<Node>),
    Or(Box<Node>, Box<Node>),
    IsNull(Box<Node>, bool),
    Abs(Box<Node>),
    Least(Box<Node>, Box<Node>),
    Greatest(Box<Node>, Box<Node>),
    /// A window function over the grid: what, its argument, the window in seconds.
    Window(Win, Box<Node>, f64),
    /// An aggregate of its argument over each event's instants (conditions over events).
    Over(Agg, Box<Node>),
}

/// The aggregates over an event's instants.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Agg {
    Min,
    Max,
    Mean,
    Integral,
}

impl Agg {
    fn named(name: &str) -> Option<Agg> {
        Some(match name {
            "event_min" => Agg::Min,
            "event_max" => Agg::Max,
            "event_mean" => Agg::Mean,
            "event_integral" => Agg::Integral,
            _ => return None,
        })
    }

    /// The aggregate of `v` over instants `a..=b`: the minimum, maximum and mean of the known
    /// values (null where none is); the integral only where every instant is known (over an
    /// unknown stretch it is unknown).
    fn of(self, v: &Float64Array, (a, b): (usize, usize), period: f64) -> Option<f64> {
        let range = a..=b.min(v.len().saturating_sub(1));
        if self == Agg::Integral && range.clone().any(|i| v.is_null(i)) {
            return None;
        }
        let mut it = range.filter(|&i| v.is_valid(i)).map(|i| v.value(i));
        match self {
            Agg::Min => it.reduce(f64::min),
            Agg::Max => it.reduce(f64::max),
            Agg::Mean | Agg::Integral => {
                let (mut sum, mut n) = (0.0, 0usize);
                for x in it.by_ref() {
                    sum += x;
                    n += 1;
                }
                (n > 0).then(|| if self == Agg::Mean { sum / n as f64 } else { sum * period })
            }
        }
    }
}

/// The window functions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Win {
    Derivative,
    Mean,
    Min,
    Max,
    Integral,
    Lag,
    Lead,
}

impl Win {
    fn named(name: &str) -> Option<Win> {
        Some(match name {
            "derivative" => Win::Derivative,
            "rolling_mean" => Win::Mean,
            "rolling_min" => Win::Min,
            "rolling_max" => Win::Max,
            "integral" => Win::Integral,
            "lag" => Win::Lag,
            "lead" => Win::Lead,
            _ => return None,
        })
    }
}

/// A compiled expression: checked, ready to evaluate on batches holding its columns.
#[derive(Debug, Clone, PartialEq)]
pub struct Expr {
    node: Node,
    ty: Ty,
    text: String,
}

impl fmt::Display for Expr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

/// Parses and checks `text`; `column` says what type a name has, or `None` for an unknown one,
/// and `known` lists the names for the message.
pub fn compile(text: &str, column: &dyn Fn(&str) -> Option<Ty>, known: &[&str]) -> Result<Expr, ExprError> {
    compile_as(text, column, known, false)
}

/// Parses and checks a condition or number over events (`keep_if`, `score`): every signal is
/// read through an aggregate over the event's instants, `event_min`, `event_max`, `event_mean`
/// or `event_integral` (whose argument may use the window functions).
pub fn compile_over_events(text: &str, column: &dyn Fn(&str) -> Option<Ty>, known: &[&str]) -> Result<Expr, ExprError> {
    compile_as(text, column, known, true)
}

fn compile_as(
    text: &str,
    column: &dyn Fn(&str) -> Option<Ty>,
    known: &[&str],
    events: bool,
) -> Result<Expr, ExprError> {
    let parsed = Parser::new(&GenericDialect {}).try_with_sql(text).and_then(|mut p| {
        let e = p.parse_expr()?;
        p.expect_token(&sqlparser::tokenizer::Token::EOF)?;
        Ok(e)
    });
    let parsed = parsed.map_err(|e| parse_error(&e.to_string(), text))?;
    let checker = Checker { column, known, events, inside: std::cell::Cell::new(false) };
    let (node, ty) = checker.node(&parsed)?;
    Ok(Expr { node, ty, text: text.to_string() })
}

/// `sqlparser`'s message with its "at Line: L, Column: C" turned into the error's position (the
/// end of the text where it ran out).
fn parse_error(message: &str, text: &str) -> ExprError {
    let num = |key: &str| {
        let rest = &message[message.find(key)? + key.len()..];
        rest.trim_start().split(|c: char| !c.is_ascii_digit()).next()?.parse::<u64>().ok()
    };
    let clean =
        message.split(" at Line:").next().unwrap_or(message).trim_start_matches("sql parser error: ").to_string();
    let lines = text.lines().count().max(1) as u64;
    let end = text.lines().last().map_or(0, |l| l.chars().count() as u64) + 1;
    let (line, column) = match (num("Line:"), num("Column:")) {
        (Some(l), Some(c)) => (l, c),
        _ if message.contains("found: EOF") => (lines, end),
        _ => (1, 1),
    };
    ExprError { message: format!("cannot parse: {clean}"), line, column }
}

struct Checker<'a> {
    column: &'a dyn Fn(&str) -> Option<Ty>,
    known: &'a [&'a str],
    /// An expression over events: signals only inside an aggregate.
    events: bool,
    /// Inside an aggregate now.
    inside: std::cell::Cell<bool>,
}

fn at(e: &ast::Expr, message: String) -> ExprError {
    let s = e.span().start;
    ExprError { message, line: s.line.max(1), column: s.column.max(1) }
}

impl Checker<'_> {
    fn want(&self, e: &ast::Expr, ty: Ty) -> Result<Node, ExprError> {
        let (n, t) = self.node(e)?;
        if t != ty && n != Node::Null {
            return Err(at(e, format!("`{e}` is {t}, where {ty} is needed")));
        }
        Ok(n)
    }

    fn node(&self, e: &ast::Expr) -> Result<(Node, Ty), ExprError> {
        use ast::Expr as E;
        let b = Box::new;
        Ok(match e {
            E::Identifier(id) => self.ident(e, &id.value)?,
            E::CompoundIdentifier(parts) => {
                let name = parts.iter().map(|p| p.value.as_str()).collect::<Vec<_>>().join(".");
                self.ident(e, &name)?
            }
            E::Value(v) => match &v.value {
                ast::Value::Number(s, _) => {
                    (Node::Number(s.parse().map_err(|_| at(e, format!("`{s}` is not a number")))?), Ty::Number)
                }
                ast::Value::Boolean(x) => (Node::Bool(Some(*x)), Ty::Bool),
                ast::Value::Null => (Node::Null, Ty::Bool),
                other => return Err(at(e, format!("`{other}`: only numbers, TRUE, FALSE and NULL are values here"))),
            },
            E::Nested(inner) => self.node(inner)?,
            E::UnaryOp { op: UnaryOperator::Minus, expr } => (Node::Neg(b(self.want(expr, Ty::Number)?)), Ty::Number),
            E::UnaryOp { op: UnaryOperator::Plus, expr } => (self.want(expr, Ty::Number)?, Ty::Number),
            E::UnaryOp { op: UnaryOperator::Not, expr } => (Node::Not(b(self.want(expr, Ty::Bool)?)), Ty::Bool),
            E::IsNull(x) => (Node::IsNull(b(self.node(x)?.0), false), Ty::Bool),
            E::IsNotNull(x) => (Node::IsNull(b(self.node(x)?.0), true), Ty::Bool),
            E::IsTrue(x) => (self.is(x, true)?, Ty::Bool),
            E::IsFalse(x) => (self.is(x, false)?, Ty::Bool),
            E::IsNotTrue(x) => (Node::Not(b(self.is(x, true)?)), Ty::Bool),
            E::IsNotFalse(x) => (Node::Not(b(self.is(x, false)?)), Ty::Bool),
            E::Between { expr, negated, low, high } => {
                let x = self.want(expr, Ty::Number)?;
                let (lo, hi) = (self.want(low, Ty::Number)?, self.want(high, Ty::Number)?);
                let inside = Node::And(b(Node::Cmp(Cmp::Ge, b(x.clone()), b(lo))), b(Node::Cmp(Cmp::Le, b(x), b(hi))));
                (if *negated { Node::Not(b(inside)) } else { inside }, Ty::Bool)
            }
            E::BinaryOp { left, op, right } => self.binary(e, left, op, right)?,
            E::Function(f) => self.function(e, f)?,
            other => return Err(at(e, format!("`{other}` is not supported in a rule expression"))),
        })
    }

    fn ident(&self, e: &ast::Expr, name: &str) -> Result<(Node, Ty), ExprError> {
        match (self.column)(name) {
            Some(_) if self.events && !self.inside.get() => Err(at(
                e,
                format!("`{name}` changes over the event: read it through {AGGREGATES} (`event_max({name})`)"),
            )),
            Some(t) => Ok((Node::Column(name.to_string(), t), t)),
            None => {
                let hint = match crate::config::de::suggest(name, self.known.iter().copied()) {
                    Some(s) => format!(", did you mean `{s}`?"),
                    None => format!("; the columns are {}", crate::config::de::list(self.known)),
                };
                Err(at(e, format!("unknown column `{name}`{hint}")))
            }
        }
    }

    fn is(&self, x: &ast::Expr, value: bool) -> Result<Node, ExprError> {
        let n = self.want(x, Ty::Bool)?;
        // `x IS TRUE` is false (not null) where x is null.
        let known = Node::IsNull(Box::new(n.clone()), true);
        let hit = if value { n } else { Node::Not(Box::new(n)) };
        Ok(Node::And(Box::new(known), Box::new(hit)))
    }

    fn binary(
        &self,
        e: &ast::Expr,
        l: &ast::Expr,
        op: &BinaryOperator,
        r: &ast::Expr,
    ) -> Result<(Node, Ty), ExprError> {
        use BinaryOperator as B;
        let b = Box::new;
        let arith = |a: Arith| -> Result<(Node, Ty), ExprError> {
            Ok((Node::Arith(a, b(self.want(l, Ty::Number)?), b(self.want(r, Ty::Number)?)), Ty::Number))
        };
        let logic = |and: bool| -> Result<(Node, Ty), ExprError> {
            let (x, y) = (b(self.want(l, Ty::Bool)?), b(self.want(r, Ty::Bool)?));
            Ok((if and { Node::And(x, y) } else { Node::Or(x, y) }, Ty::Bool))
        };
        let compare = |c: Cmp| -> Result<(Node, Ty), ExprError> {
            let (x, tx) = self.node(l)?;
            let (y, ty) = self.node(r)?;
            let ordered = !matches!(c, Cmp::Eq | Cmp::Ne);
            if (tx != ty && x != Node::Null && y != Node::Null) || (ordered && (tx == Ty::Bool || ty == Ty::Bool)) {
                return Err(at(e, format!("cannot compare {tx} with {ty} by `{op}`")));
            }
            Ok((Node::Cmp(c, b(x), b(y)), Ty::Bool))
        };
        match op {
            B::Plus => arith(Arith::Add),
            B::Minus => arith(Arith::Sub),
            B::Multiply => arith(Arith::Mul),
            B::Divide => arith(Arith::Div),
            B::And => logic(true),
            B::Or => logic(false),
            B::Eq => compare(Cmp::Eq),
            B::NotEq => compare(Cmp::Ne),
            B::Lt => compare(Cmp::Lt),
            B::LtEq => compare(Cmp::Le),
            B::Gt => compare(Cmp::Gt),
            B::GtEq => compare(Cmp::Ge),
            other => Err(at(e, format!("operator `{other}` is not supported in a rule expression"))),
        }
    }

    fn function(&self, e: &ast::Expr, f: &ast::Function) -> Result<(Node, Ty), ExprError> {
        let name = f.name.to_string().to_ascii_lowercase();
        let args: Vec<&ast::Expr> = match &f.args {
            ast::FunctionArguments::List(list) => list
                .args
                .iter()
                .map(|a| match a {
                    ast::FunctionArg::Unnamed(ast::FunctionArgExpr::Expr(x)) => Ok(x),
                    other => Err(at(e, format!("argument `{other}` of `{name}` is not an expression"))),
                })
                .collect::<Result<_, _>>()?,
            _ => Vec::new(),
        };
        let arity = |n: usize| {
            if args.len() == n {
                Ok(())
            } else {
                Err(at(e, format!("`{name}` takes {n} argument(s), not {}", args.len())))
            }
        };
        let num = |i: usize| self.want(args[i], Ty::Number).map(Box::new);
        if let Some(win) = Win::named(&name) {
            return self.window(e, win, &name, &args);
        }
        if let Some(agg) = Agg::named(&name) {
            if !self.events {
                return Err(at(e, format!("`{name}` is over an event's instants: it is for `keep_if` and `score`")));
            }
            if self.inside.get() {
                return Err(at(e, format!("`{name}` inside another of {AGGREGATES}")));
            }
            arity(1)?;
            self.inside.set(true);
            let x = self.node(args[0]);
            self.inside.set(false);
            // The aggregates of a condition are those of 0 / 1 (`event_mean(x > 2)`: the share).
            return Ok((Node::Over(agg, Box::new(x?.0)), Ty::Number));
        }
        Ok(match name.as_str() {
            "abs" => {
                arity(1)?;
                (Node::Abs(num(0)?), Ty::Number)
            }
            "least" => {
                arity(2)?;
                (Node::Least(num(0)?, num(1)?), Ty::Number)
            }
            "greatest" => {
                arity(2)?;
                (Node::Greatest(num(0)?, num(1)?), Ty::Number)
            }
            _ => return Err(at(e, format!("unknown function `{name}`; there are {FUNCTIONS}"))),
        })
    }

    /// A window function: its argument and its window, a positive number of seconds (optional
    /// for `derivative` only).
    fn window(&self, e: &ast::Expr, win: Win, name: &str, args: &[&ast::Expr]) -> Result<(Node, Ty), ExprError> {
        let optional = win == Win::Derivative && args.len() == 1;
        if args.len() != 2 && !optional {
            let takes = if win == Win::Derivative { "1 or 2" } else { "2" };
            return Err(at(
                e,
                format!("`{name}` takes {takes} arguments (a value and a window in seconds), not {}", args.len()),
            ));
        }
        let (x, ty) = match (win, self.node(args[0])?) {
            (Win::Lag | Win::Lead, (x, ty)) => (x, ty),
            // The derivative of a condition means nothing; its rolling values and integral are
            // those of 0 / 1 (`rolling_min(lead_present, 5) = 1`: present throughout 5 s).
            (Win::Derivative, _) => (self.want(args[0], Ty::Number)?, Ty::Number),
            (_, (x, _)) => (x, Ty::Number),
        };
        let seconds = match args.get(1) {
            None => 0.0,
            Some(w) => match self.node(w)?.0 {
                Node::Number(s) if s > 0.0 && s.is_finite() => s,
                _ => {
                    return Err(at(
                        w,
                        format!("the window of `{name}` must be a positive number of seconds, not `{w}`"),
                    ));
                }
            },
        };
        Ok((Node::Window(win, Box::new(x), seconds), ty))
    }
}

/// The functions, for messages.
const FUNCTIONS: &str = "abs, least, greatest, derivative, rolling_mean, rolling_min, rolling_max, integral, lag and \
     lead (and over events event_min, event_max, event_mean and event_integral)";

/// The aggregates over events, for messages.
const AGGREGATES: &str = "`event_min`, `event_max`, `event_mean` or `event_integral`";

/// A value while evaluating: an array of the batch's length, or a scalar.
enum Val {
    Array(ArrayRef),
    Number(f64),
    Bool(Option<bool>),
}

impl Val {
    fn datum(&self) -> Box<dyn Datum + '_> {
        match self {
            Val::Array(a) => Box::new(a.clone()),
            Val::Number(x) => Box::new(Scalar::new(Float64Array::from(vec![*x]))),
            Val::Bool(b) => Box::new(Scalar::new(BooleanArray::from(vec![*b]))),
        }
    }

    fn array(self, n: usize) -> ArrayRef {
        match self {
            Val::Array(a) => a,
            Val::Number(x) => Arc::new(Float64Array::from(vec![x; n])),
            Val::Bool(b) => Arc::new(BooleanArray::from(vec![b; n])),
        }
    }
}

impl Expr {
    /// Its type.
    pub fn ty(&self) -> Ty {
        self.ty
    }

    /// The columns it reads.
    pub fn columns(&self) -> Vec<String> {
        fn walk(n: &Node, out: &mut Vec<String>) {
            match n {
                Node::Column(c, _) => {
                    if !out.contains(c) {
                        out.push(c.clone())
                    }
                }
                Node::Neg(x)
                | Node::Not(x)
                | Node::IsNull(x, _)
                | Node::Abs(x)
                | Node::Window(_, x, _)
                | Node::Over(_, x) => walk(x, out),
                Node::Arith(_, a, b)
                | Node::Cmp(_, a, b)
                | Node::And(a, b)
                | Node::Or(a, b)
                | Node::Least(a, b)
                | Node::Greatest(a, b) => {
                    walk(a, out);
                    walk(b, out)
                }
                Node::Number(_) | Node::Bool(_) | Node::Null => {}
            }
        }
        let mut out = Vec::new();
        walk(&self.node, &mut out);
        out
    }

    /// Evaluates it on every row of `batch` (which holds its columns): a float64 array for a
    /// number, a boolean array for a condition.
    pub fn eval(&self, batch: &RecordBatch) -> Result<ArrayRef, String> {
        self.eval_at(batch, None)
    }

    /// Evaluates it on a batch whose rows are the instants of a regular grid `period_s` apart,
    /// where window functions have a meaning.
    pub fn eval_on_grid(&self, batch: &RecordBatch, period_s: f64) -> Result<ArrayRef, String> {
        self.eval_at(batch, Some(period_s))
    }

    /// Evaluates an expression over events (from [`compile_over_events`]) on a grid: one value
    /// per span of instants (`a..=b`) of `batch`.
    pub fn eval_over_spans(
        &self,
        batch: &RecordBatch,
        period_s: f64,
        spans: &[(usize, usize)],
    ) -> Result<ArrayRef, String> {
        let cx = Cx { batch, grid: Some(period_s), len: spans.len(), spans: Some(spans) };
        cx.eval(&self.node).map(|v| v.array(spans.len())).map_err(|e| format!("`{}`: {e}", self.text))
    }

    fn eval_at(&self, batch: &RecordBatch, grid: Option<f64>) -> Result<ArrayRef, String> {
        let n = batch.num_rows();
        let cx = Cx { batch, grid, len: n, spans: None };
        cx.eval(&self.node).map(|v| v.array(n)).map_err(|e| format!("`{}`: {e}", self.text))
    }

    /// Whether it uses a window function (and so needs a grid).
    pub fn has_windows(&self) -> bool {
        fn walk(n: &Node) -> bool {
            match n {
                Node::Window(..) => true,
                Node::Neg(x) | Node::Not(x) | Node::IsNull(x, _) | Node::Abs(x) | Node::Over(_, x) => walk(x),
                Node::Arith(_, a, b)
                | Node::Cmp(_, a, b)
                | Node::And(a, b)
                | Node::Or(a, b)
                | Node::Least(a, b)
                | Node::Greatest(a, b) => walk(a) || walk(b),
                Node::Column(..) | Node::Number(_) | Node::Bool(_) | Node::Null => false,
            }
        }
        walk(&self.node)
    }

    /// Evaluates a condition: true where it holds, false where it does not or is null.
    pub fn holds(&self, batch: &RecordBatch) -> Result<Vec<bool>, String> {
        let a = self.eval(batch)?;
        let b = a.as_boolean_opt().ok_or_else(|| format!("`{}` is a number, not a condition", self.text))?;
        Ok((0..b.len()).map(|i| b.is_valid(i) && b.value(i)).collect())
    }
}

/// What an expression is evaluated over: a batch, and the grid period where it is a grid; over
/// events, the events' spans of instants (`len` values, one per span), else `len` rows.
struct Cx<'a> {
    batch: &'a RecordBatch,
    grid: Option<f64>,
    len: usize,
    spans: Option<&'a [(usize, usize)]>,
}

impl Cx<'_> {
    // long: one match arm per node kind of the expression tree, each a few lines of arrow
    // kernels; the tree's evaluator reads best as the one match.
    fn eval(&self, n: &Node) -> Result<Val, arrow::error::ArrowError> {
        use arrow::error::ArrowError as E;
        let batch = self.batch;
        let len = self.len;
        let both = |a: &Node, b: &Node| -> Result<(Val, Val), E> { Ok((self.eval(a)?, self.eval(b)?)) };
        Ok(match n {
            Node::Column(c, ty) => {
                let col = batch.column_by_name(c).ok_or_else(|| E::SchemaError(format!("no column `{c}`")))?;
                Val::Array(match ty {
                    Ty::Number => arrow::compute::cast(col, &DataType::Float64)?,
                    Ty::Bool => col.clone(),
                })
            }
            Node::Number(x) => Val::Number(*x),
            Node::Bool(b) => Val::Bool(*b),
            Node::Null => Val::Bool(None),
            Node::Neg(x) => Val::Array(numeric::neg(&self.eval(x)?.array(len))?),
            Node::Not(x) => Val::Array(Arc::new(boolean::not(self.eval(x)?.array(len).as_boolean())?)),
            Node::Arith(op, a, b) => {
                let (x, y) = both(a, b)?;
                type Kernel = fn(&dyn Datum, &dyn Datum) -> Result<ArrayRef, E>;
                let kernel: Kernel = match op {
                    Arith::Add => numeric::add,
                    Arith::Sub => numeric::sub,
                    Arith::Mul => numeric::mul,
                    // Division by zero is null, not an error that stops the drive.
                    Arith::Div => return Ok(Val::Array(divide(&x.array(len), &y.array(len)))),
                };
                Val::Array(kernel(x.datum().as_ref(), y.datum().as_ref())?)
            }
            Node::Cmp(op, a, b) => {
                let (x, y) = both(a, b)?;
                if matches!(x, Val::Bool(None)) || matches!(y, Val::Bool(None)) {
                    return Ok(Val::Array(Arc::new(BooleanArray::new_null(len))));
                }
                let (x, y) = (x.datum(), y.datum());
                let r = match op {
                    Cmp::Eq => cmp::eq(x.as_ref(), y.as_ref())?,
                    Cmp::Ne => cmp::neq(x.as_ref(), y.as_ref())?,
                    Cmp::Lt => cmp::lt(x.as_ref(), y.as_ref())?,
                    Cmp::Le => cmp::lt_eq(x.as_ref(), y.as_ref())?,
                    Cmp::Gt => cmp::gt(x.as_ref(), y.as_ref())?,
                    Cmp::Ge => cmp::gt_eq(x.as_ref(), y.as_ref())?,
                };
                Val::Array(Arc::new(r))
            }
            Node::And(a, b) | Node::Or(a, b) => {
                let (x, y) = both(a, b)?;
                let (x, y) = (x.array(len), y.array(len));
                let f = if matches!(n, Node::And(..)) { boolean::and_kleene } else { boolean::or_kleene };
                Val::Array(Arc::new(f(x.as_boolean(), y.as_boolean())?))
            }
            Node::IsNull(x, negated) => {
                let a = self.eval(x)?.array(len);
                let r = if *negated { arrow::compute::is_not_null(&a)? } else { arrow::compute::is_null(&a)? };
                Val::Array(Arc::new(r))
            }
            Node::Abs(x) => {
                let a = self.eval(x)?.array(len);
                Val::Array(Arc::new(
                    a.as_primitive::<arrow::datatypes::Float64Type>()
                        .unary::<_, arrow::datatypes::Float64Type>(f64::abs),
                ))
            }
            Node::Least(a, b) | Node::Greatest(a, b) => {
                let (x, y) = both(a, b)?;
                let (x, y) = (x.array(len), y.array(len));
                let (x, y) = (
                    x.as_primitive::<arrow::datatypes::Float64Type>(),
                    y.as_primitive::<arrow::datatypes::Float64Type>(),
                );
                let least = matches!(n, Node::Least(..));
                let r: Float64Array =
                    x.iter().zip(y.iter()).map(|(p, q)| Some(if least { p?.min(q?) } else { p?.max(q?) })).collect();
                Val::Array(Arc::new(r))
            }
            Node::Window(win, x, seconds) => {
                let period =
                    self.grid.ok_or_else(|| E::ComputeError("window functions need a regular time grid".into()))?;
                Val::Array(window(*win, &self.eval(x)?.array(len), *seconds, period))
            }
            Node::Over(agg, x) => {
                let spans = self.spans.ok_or_else(|| E::ComputeError("event aggregates need events".into()))?;
                let rows = batch.num_rows();
                let inner = Cx { batch, grid: self.grid, len: rows, spans: None };
                let v = arrow::compute::cast(&inner.eval(x)?.array(rows), &DataType::Float64)?;
                let v = v.as_primitive::<arrow::datatypes::Float64Type>();
                let period = self.grid.unwrap_or(1.0);
                Val::Array(Arc::new(spans.iter().map(|&s| agg.of(v, s, period)).collect::<Float64Array>()))
            }
        })
    }
}

/// A window function over an array of grid instants `period` seconds apart.
fn window(win: Win, a: &ArrayRef, seconds: f64, period: f64) -> ArrayRef {
    let n = a.len();
    let k = ((seconds / period).round() as usize).max(1);
    if let Some(b) = a.as_boolean_opt()
        && matches!(win, Win::Lag | Win::Lead)
    {
        // lag / lead of a condition.
        let get = |i: Option<usize>| i.filter(|&i| i < n && b.is_valid(i)).map(|i| b.value(i));
        let r: BooleanArray = (0..n).map(|i| get(shift(win, i, k))).collect();
        return Arc::new(r);
    }
    let a = arrow::compute::cast(a, &DataType::Float64).expect("numbers and booleans cast to float64");
    let x = a.as_primitive::<arrow::datatypes::Float64Type>();
    let v: Vec<Option<f64>> = x.iter().collect();
    let r: Float64Array = match win {
        Win::Lag | Win::Lead => (0..n).map(|i| shift(win, i, k).and_then(|j| v.get(j).copied().flatten())).collect(),
        Win::Derivative => {
            // Half the window on each side: one instant by default.
            let h = if seconds > 0.0 { ((seconds / period / 2.0).round() as usize).max(1) } else { 1 };
            (0..n)
                .map(|i| {
                    let (lo, hi) = (i.saturating_sub(h), (i + h).min(n.saturating_sub(1)));
                    // One-sided where a side is unknown (beside a gap), as at the ends.
                    let (lo, hi) = match (v[lo], v[hi]) {
                        (None, Some(_)) if v[i].is_some() => (i, hi),
                        (Some(_), None) if v[i].is_some() => (lo, i),
                        _ => (lo, hi),
                    };
                    match (v[lo], v[hi]) {
                        (Some(p), Some(q)) if hi > lo => Some((q - p) / ((hi - lo) as f64 * period)),
                        _ => None,
                    }
                })
                .collect()
        }
        Win::Mean | Win::Integral => {
            // Trailing sums of the window's k + 1 instants (k for the integral).
            let span = if win == Win::Integral { k } else { k + 1 };
            let (mut sum, mut count) = (0.0, 0usize);
            (0..n)
                .map(|i| {
                    if let Some(x) = v[i] {
                        sum += x;
                        count += 1;
                    }
                    if i >= span
                        && let Some(x) = v[i - span]
                    {
                        sum -= x;
                        count -= 1;
                    }
                    (count > 0).then(|| if win == Win::Integral { sum * period } else { sum / count as f64 })
                })
                .collect()
        }
        Win::Min | Win::Max => rolling_extreme(&v, k + 1, win == Win::Max).into_iter().collect(),
    };
    Arc::new(r)
}

/// The instant `k` before (`lag`) or after (`lead`) `i`.
fn shift(win: Win, i: usize, k: usize) -> Option<usize> {
    if win == Win::Lag { i.checked_sub(k) } else { Some(i + k) }
}

/// The trailing minimum or maximum over `span` instants (nulls skipped), with a monotonic
/// queue: linear in the length.
fn rolling_extreme(v: &[Option<f64>], span: usize, max: bool) -> Vec<Option<f64>> {
    let mut q: std::collections::VecDeque<usize> = std::collections::VecDeque::new();
    let better = |a: f64, b: f64| if max { a >= b } else { a <= b };
    (0..v.len())
        .map(|i| {
            if let Some(x) = v[i] {
                while q.back().is_some_and(|&j| v[j].is_some_and(|y| better(x, y))) {
                    q.pop_back();
                }
                q.push_back(i);
            }
            while q.front().is_some_and(|&j| j + span <= i) {
                q.pop_front();
            }
            q.front().and_then(|&j| v[j])
        })
        .collect()
}

fn divide(a: &ArrayRef, b: &ArrayRef) -> ArrayRef {
    let (a, b) = (a.as_primitive::<arrow::datatypes::Float64Type>(), b.as_primitive::<arrow::datatypes::Float64Type>());
    let r: Float64Array = a
        .iter()
        .zip(b.iter())
        .map(|(x, y)| match (x, y) {
            (Some(x), Some(y)) if y != 0.0 => Some(x / y),
            _ => None,
        })
        .collect();
    Arc::new(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::datatypes::{Field, Schema};

    fn batch() -> RecordBatch {
        let schema = Schema::new(vec![
            Field::new("speed_kmh", DataType::Float64, true),
            Field::new("yaw_rate_dps", DataType::Float32, true),
            Field::new("lead_present", DataType::Boolean, true),
        ]);
        RecordBatch::try_new(
            Arc::new(schema),
            vec![
                Arc::new(Float64Array::from(vec![Some(0.0), Some(30.0), Some(60.0), None])),
                Arc::new(arrow::array::Float32Array::from(vec![Some(10.0), Some(-12.0), Some(2.0), Some(20.0)])),
                Arc::new(BooleanArray::from(vec![Some(true), None, Some(false), Some(true)])),
            ],
        )
        .unwrap()
    }

    fn cols(name: &str) -> Option<Ty> {
        match name {
            "speed_kmh" | "yaw_rate_dps" => Some(Ty::Number),
            "lead_present" => Some(Ty::Bool),
            _ => None,
        }
    }

    const KNOWN: &[&str] = &["speed_kmh", "yaw_rate_dps", "lead_present"];

    fn holds(text: &str) -> Vec<bool> {
        compile(text, &cols, KNOWN).unwrap().holds(&batch()).unwrap()
    }

    #[test]
    fn conditions_evaluate_row_by_row_with_nulls_as_false() {
        assert_eq!(holds("abs(yaw_rate_dps) > 8 AND speed_kmh > 5"), [false, true, false, false]);
        assert_eq!(holds("speed_kmh BETWEEN 20 AND 60"), [false, true, true, false]);
        assert_eq!(holds("NOT lead_present OR speed_kmh IS NULL"), [false, false, true, true]);
        assert_eq!(holds("lead_present IS NOT TRUE"), [false, true, true, false]);
        assert_eq!(holds("(speed_kmh - 10) / 2 >= 10 AND greatest(yaw_rate_dps, 0) = 0"), [false, true, false, false]);
        assert_eq!(holds("-yaw_rate_dps > 5 OR least(speed_kmh, 1) < 0"), [false, true, false, false]);
    }

    #[test]
    fn numbers_evaluate_to_floats_and_division_by_zero_is_null() {
        let e = compile("speed_kmh / 3.6 / (yaw_rate_dps - 10)", &cols, KNOWN).unwrap();
        assert_eq!(e.ty(), Ty::Number);
        let a = e.eval(&batch()).unwrap();
        let a = a.as_primitive::<arrow::datatypes::Float64Type>();
        assert!(a.is_null(0), "x / 0 is null");
        assert!((a.value(1) - 30.0 / 3.6 / -22.0).abs() < 1e-12);
        assert_eq!(e.columns(), ["speed_kmh", "yaw_rate_dps"]);
    }

    #[test]
    fn bad_expressions_are_refused_with_their_position() {
        let err = |text: &str| compile(text, &cols, KNOWN).unwrap_err();
        let e = err("speed_kmh > 5 AND yaw_rate > 8");
        assert!(e.message.contains("unknown column `yaw_rate`, did you mean `yaw_rate_dps`?"), "{e}");
        assert_eq!(e.column, 19, "{e}");
        let e = err("speed_kmh > 5 AND lead_present + 1 > 0");
        assert!(e.message.contains("`lead_present` is a boolean, where a number is needed"), "{e}");
        assert_eq!(e.column, 19);
        let e = err("speed_kmh >");
        assert!(e.message.starts_with("cannot parse"), "{e}");
        assert_eq!(e.column, 12, "{e}");
        let e = err("sqrt(speed_kmh) > 2");
        assert!(e.message.contains("unknown function `sqrt`"), "{e}");
        let e = err("speed_kmh > 5 speed_kmh");
        assert!(e.message.starts_with("cannot parse"), "trailing text: {e}");
        let e = err("lead_present > 1");
        assert!(e.message.contains("cannot compare a boolean with a number"), "{e}");
        let e = err("speed_kmh LIKE 'a%'");
        assert!(e.message.contains("not supported"), "{e}");
    }

    fn grid(x: &[Option<f64>]) -> RecordBatch {
        let schema = Schema::new(vec![Field::new("x", DataType::Float64, true)]);
        RecordBatch::try_new(Arc::new(schema), vec![Arc::new(Float64Array::from(x.to_vec()))]).unwrap()
    }

    fn on_grid(text: &str, x: &[Option<f64>], period: f64) -> Vec<Option<f64>> {
        let known = |n: &str| (n == "x").then_some(Ty::Number);
        let e = compile(text, &known, &["x"]).unwrap();
        assert!(e.has_windows());
        let a = e.eval_on_grid(&grid(x), period).unwrap();
        a.as_primitive::<arrow::datatypes::Float64Type>().iter().collect()
    }

    #[test]
    fn window_functions_run_over_the_grid_in_seconds() {
        let x: Vec<Option<f64>> = [0.0, 1.0, 2.0, 4.0, 8.0].map(Some).to_vec();
        // Central differences, one-sided at the ends; 0.5 s apart.
        assert_eq!(on_grid("derivative(x)", &x, 0.5), [2.0, 2.0, 3.0, 6.0, 8.0].map(Some));
        assert_eq!(on_grid("rolling_max(x, 1)", &x, 0.5), [0.0, 1.0, 2.0, 4.0, 8.0].map(Some));
        assert_eq!(on_grid("rolling_min(x, 1)", &x, 0.5), [0.0, 0.0, 0.0, 1.0, 2.0].map(Some));
        assert_eq!(on_grid("rolling_mean(x, 0.5)", &x, 0.5), [0.0, 0.5, 1.5, 3.0, 6.0].map(Some));
        assert_eq!(on_grid("integral(x, 1)", &x, 0.5), [0.0, 0.5, 1.5, 3.0, 6.0].map(Some));
        assert_eq!(on_grid("lag(x, 1)", &x, 0.5), [None, None, Some(0.0), Some(1.0), Some(2.0)]);
        assert_eq!(on_grid("lead(x, 0.5) - x", &x, 0.5), [Some(1.0), Some(1.0), Some(2.0), Some(4.0), None]);
        // Nulls are skipped by the rolling functions and null a difference.
        let holes = [Some(5.0), None, Some(1.0), None];
        assert_eq!(on_grid("rolling_min(x, 1)", &holes, 0.5), [Some(5.0), Some(5.0), Some(1.0), Some(1.0)]);
        assert_eq!(on_grid("derivative(x)", &holes, 1.0), [None, Some(-2.0), None, None]);
        // Beside a null, one-sided.
        let gap = [Some(0.0), Some(1.0), Some(3.0), None, Some(4.0), Some(6.0)];
        assert_eq!(
            on_grid("derivative(x)", &gap, 1.0),
            [Some(1.0), Some(1.5), Some(2.0), Some(0.5), Some(2.0), Some(2.0)]
        );
    }

    #[test]
    fn rolling_values_of_a_condition_are_those_of_zero_and_one() {
        let schema = Schema::new(vec![Field::new("p", DataType::Boolean, true)]);
        let b = RecordBatch::try_new(
            Arc::new(schema),
            vec![Arc::new(BooleanArray::from(vec![Some(false), Some(true), Some(true), None]))],
        )
        .unwrap();
        let known = |n: &str| (n == "p").then_some(Ty::Bool);
        let e = compile("rolling_min(p, 1) = 1", &known, &["p"]).unwrap();
        let a = e.eval_on_grid(&b, 1.0).unwrap();
        assert_eq!(a.as_boolean().iter().collect::<Vec<_>>(), [Some(false), Some(false), Some(true), Some(true)]);
        assert!(compile("derivative(p) > 0", &known, &["p"]).is_err());
        let lagged = compile("lag(p, 1)", &known, &["p"]).unwrap();
        assert_eq!(lagged.ty(), Ty::Bool);
    }

    #[test]
    fn window_functions_need_a_grid_and_a_positive_window() {
        let known = |n: &str| (n == "x").then_some(Ty::Number);
        let e = compile("rolling_mean(x, 2) > 1", &known, &["x"]).unwrap();
        assert!(e.eval(&grid(&[Some(1.0)])).unwrap_err().contains("regular time grid"));
        let err = compile("rolling_mean(x, -2) > 1", &known, &["x"]).unwrap_err();
        assert!(err.message.contains("positive number of seconds"), "{err}");
        assert_eq!(err.column, 18, "{err}");
        let err = compile("integral(x) > 1", &known, &["x"]).unwrap_err();
        assert!(err.message.contains("takes 2 arguments"), "{err}");
    }

    #[test]
    fn conditions_over_events_aggregate_each_events_instants() {
        let known = |n: &str| (n == "x").then_some(Ty::Number);
        let over = |text: &str| compile_over_events(text, &known, &["x"]);
        let x: Vec<Option<f64>> = vec![Some(1.0), Some(-2.0), None, Some(4.0), Some(3.0), Some(-1.0)];
        let spans = [(0, 1), (1, 4), (2, 2), (3, 5)];
        let num = |text: &str| -> Vec<Option<f64>> {
            let a = over(text).unwrap().eval_over_spans(&grid(&x), 0.5, &spans).unwrap();
            a.as_primitive::<arrow::datatypes::Float64Type>().iter().collect()
        };
        assert_eq!(num("event_min(x)"), [Some(-2.0), Some(-2.0), None, Some(-1.0)]);
        assert_eq!(num("event_max(abs(x))"), [Some(2.0), Some(4.0), None, Some(4.0)]);
        // Over an unknown instant the integral is unknown.
        assert_eq!(num("event_integral(x)"), [Some(-0.5), None, None, Some(3.0)]);
        assert_eq!(num("event_mean(x > 0) * 3"), [Some(1.5), Some(2.0), None, Some(2.0)]);
        // Window functions inside run over the whole grid, before the aggregate.
        assert_eq!(num("event_max(lag(x, 0.5))"), [Some(1.0), Some(4.0), Some(-2.0), Some(4.0)]);
        let a = over("event_max(x) > 3 AND event_min(x) > -1.5").unwrap();
        let b = a.eval_over_spans(&grid(&x), 0.5, &spans).unwrap();
        assert_eq!(b.as_boolean().iter().collect::<Vec<_>>(), [Some(false), Some(false), None, Some(true)]);
        // A signal outside an aggregate, an aggregate in an aggregate or outside events: refused.
        let e = over("x > 2").unwrap_err();
        assert!(e.message.contains("`x` changes over the event: read it through `event_min`"), "{e}");
        let e = over("event_max(event_min(x)) > 2").unwrap_err();
        assert!(e.message.contains("`event_min` inside another"), "{e}");
        let e = compile("event_max(x) > 2", &known, &["x"]).unwrap_err();
        assert!(e.message.contains("for `keep_if` and `score`"), "{e}");
    }
}
