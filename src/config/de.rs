//! A serde deserializer over the marked YAML tree: typed config structs are read straight from
//! it, and every error carries the position of the node it arose at.

use std::fmt;

use serde::de::{self, DeserializeSeed, Error as _, IntoDeserializer, Visitor};

use super::yaml::{Node, NodeKind, Pos};

/// A deserialization error with the position of the offending node.
#[derive(Debug, Clone, PartialEq)]
pub struct DeError {
    /// The message, with a suggestion where one helps.
    pub message: String,
    /// Where; set by the innermost node that saw the error.
    pub pos: Option<Pos>,
    /// For unknown keys: the key, to locate it precisely.
    pub unknown_key: Option<String>,
}

impl DeError {
    fn at(mut self, pos: Pos) -> Self {
        self.pos.get_or_insert(pos);
        self
    }
}

impl fmt::Display for DeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for DeError {}

/// `did you mean `x`?` for the closest of `candidates`, if any is close.
pub fn suggest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .into_iter()
        .map(|c| (strsim::jaro_winkler(word, c), c))
        .filter(|(s, _)| *s > 0.8)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c)
}

/// Formats a list of names as `` `a`, `b`, `c` ``.
pub fn list(names: &[&str]) -> String {
    names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
}

impl de::Error for DeError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        DeError { message: msg.to_string(), pos: None, unknown_key: None }
    }
    fn unknown_field(field: &str, expected: &'static [&'static str]) -> Self {
        let message = match suggest(field, expected.iter().copied()) {
            Some(s) => format!("unknown key `{field}`, did you mean `{s}`?"),
            None if expected.is_empty() => format!("unknown key `{field}`: this takes no keys"),
            None => format!("unknown key `{field}`; expected one of {}", list(expected)),
        };
        DeError { message, pos: None, unknown_key: Some(field.to_string()) }
    }
    fn unknown_variant(variant: &str, expected: &'static [&'static str]) -> Self {
        let message = match suggest(variant, expected.iter().copied()) {
            Some(s) => format!("unknown value `{variant}`, did you mean `{s}`?"),
            None => format!("unknown value `{variant}`; expected one of {}", list(expected)),
        };
        DeError { message, pos: None, unknown_key: None }
    }
    fn missing_field(field: &'static str) -> Self {
        DeError { message: format!("missing key `{field}`"), pos: None, unknown_key: None }
    }
    fn invalid_type(unexp: de::Unexpected<'_>, exp: &dyn de::Expected) -> Self {
        Self::custom(format_args!("expected {exp}, found {unexp}"))
    }
}

/// Deserializes `T` from a node.
pub fn from_node<'de, T: de::Deserialize<'de>>(node: &'de Node) -> Result<T, DeError> {
    T::deserialize(NodeDe(node)).map_err(|e: DeError| e.at(node.pos))
}

/// Deserializes `T` from a mapping node, ignoring the keys in `skip`.
pub fn from_map_without<'de, T: de::Deserialize<'de>>(
    node: &'de Node,
    skip: &'static [&'static str],
) -> Result<T, DeError> {
    match &node.kind {
        NodeKind::Map(entries) => {
            let access = MapAccess {
                iter: entries.iter().filter(move |(k, _)| !skip.iter().any(|s| k.as_str() == Some(s))),
                value: None,
            };
            T::deserialize(MapDe(access)).map_err(|e: DeError| e.at(node.pos))
        }
        _ => Err(DeError::custom(format_args!("expected a mapping, found {}", node.shape())).at(node.pos)),
    }
}

struct MapDe<'a, I>(MapAccess<'a, I>);

impl<'de, I: Iterator<Item = &'de (Node, Node)>> de::Deserializer<'de> for MapDe<'de, I> {
    type Error = DeError;
    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        visitor.visit_map(self.0)
    }
    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit
        unit_struct newtype_struct seq tuple tuple_struct map struct enum identifier ignored_any
    }
}

struct NodeDe<'a>(&'a Node);

impl NodeDe<'_> {
    fn scalar(&self) -> Result<&str, DeError> {
        match &self.0.kind {
            NodeKind::Scalar { value, .. } => Ok(value),
            _ => Err(DeError::custom(format_args!("expected a value, found {}", self.0.shape()))),
        }
    }
    fn number<T: std::str::FromStr>(&self, what: &str) -> Result<T, DeError> {
        let s = self.scalar()?;
        s.trim().parse::<T>().map_err(|_| DeError::custom(format_args!("expected {what}, found `{s}`")))
    }
}

macro_rules! number {
    ($($method:ident $visit:ident $t:ty, $what:literal;)*) => {$(
        fn $method<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
            let v: $t = self.number($what)?;
            visitor.$visit(v).map_err(|e: DeError| e.at(self.0.pos))
        }
    )*};
}

impl<'de> de::Deserializer<'de> for NodeDe<'de> {
    type Error = DeError;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        let pos = self.0.pos;
        let r = match &self.0.kind {
            NodeKind::Scalar { value, plain: true } => {
                if self.0.is_null() {
                    visitor.visit_unit()
                } else if value == "true" {
                    visitor.visit_bool(true)
                } else if value == "false" {
                    visitor.visit_bool(false)
                } else if let Ok(i) = value.parse::<i64>() {
                    visitor.visit_i64(i)
                } else if let Ok(f) = value.parse::<f64>() {
                    visitor.visit_f64(f)
                } else {
                    visitor.visit_str(value)
                }
            }
            NodeKind::Scalar { value, plain: false } => visitor.visit_str(value),
            NodeKind::Seq(items) => visitor.visit_seq(SeqAccess(items.iter())),
            NodeKind::Map(entries) => visitor.visit_map(MapAccess { iter: entries.iter(), value: None }),
        };
        r.map_err(|e: DeError| e.at(pos))
    }

    number! {
        deserialize_i8 visit_i8 i8, "an integer";
        deserialize_i16 visit_i16 i16, "an integer";
        deserialize_i32 visit_i32 i32, "an integer";
        deserialize_i64 visit_i64 i64, "an integer";
        deserialize_u8 visit_u8 u8, "a non-negative integer (0 to 255)";
        deserialize_u16 visit_u16 u16, "a non-negative integer";
        deserialize_u32 visit_u32 u32, "a non-negative integer";
        deserialize_u64 visit_u64 u64, "a non-negative integer";
        deserialize_f32 visit_f32 f32, "a number";
        deserialize_f64 visit_f64 f64, "a number";
    }

    fn deserialize_bool<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        match self.scalar()? {
            "true" | "yes" | "on" => visitor.visit_bool(true),
            "false" | "no" | "off" => visitor.visit_bool(false),
            other => Err(DeError::custom(format_args!("expected true or false, found `{other}`"))),
        }
        .map_err(|e: DeError| e.at(self.0.pos))
    }

    fn deserialize_str<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        let s = self.scalar().map_err(|e: DeError| e.at(self.0.pos))?;
        visitor.visit_str(s).map_err(|e: DeError| e.at(self.0.pos))
    }
    fn deserialize_string<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        self.deserialize_str(visitor)
    }
    fn deserialize_identifier<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        self.deserialize_str(visitor)
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        if self.0.is_null() { visitor.visit_none() } else { visitor.visit_some(self) }
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, DeError> {
        let pos = self.0.pos;
        match &self.0.kind {
            NodeKind::Scalar { value, .. } => visitor
                .visit_enum(IntoDeserializer::<DeError>::into_deserializer(value.as_str()))
                .map_err(|e: DeError| e.at(pos)),
            NodeKind::Map(entries) if entries.len() == 1 => {
                visitor.visit_enum(EnumAccess(&entries[0])).map_err(|e: DeError| e.at(pos))
            }
            _ => Err(DeError::custom(format_args!("expected a name, found {}", self.0.shape())).at(pos)),
        }
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(self, _name: &'static str, visitor: V) -> Result<V::Value, DeError> {
        visitor.visit_newtype_struct(self)
    }

    fn deserialize_seq<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, DeError> {
        match &self.0.kind {
            NodeKind::Seq(items) => visitor.visit_seq(SeqAccess(items.iter())).map_err(|e: DeError| e.at(self.0.pos)),
            // A single value where a list is expected is a list of one.
            NodeKind::Scalar { .. } if !self.0.is_null() => {
                visitor.visit_seq(SeqAccess(std::slice::from_ref(self.0).iter())).map_err(|e: DeError| e.at(self.0.pos))
            }
            _ => Err(DeError::custom(format_args!("expected a list, found {}", self.0.shape())).at(self.0.pos)),
        }
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, DeError> {
        match &self.0.kind {
            NodeKind::Map(entries) => visitor
                .visit_map(MapAccess { iter: entries.iter(), value: None })
                .map_err(|e: DeError| e.at(self.0.pos)),
            _ => Err(DeError::custom(format_args!("expected a mapping, found {}", self.0.shape())).at(self.0.pos)),
        }
    }

    serde::forward_to_deserialize_any! {
        i128 u128 char bytes byte_buf unit unit_struct tuple tuple_struct map ignored_any
    }
}

struct SeqAccess<'a>(std::slice::Iter<'a, Node>);

impl<'de> de::SeqAccess<'de> for SeqAccess<'de> {
    type Error = DeError;
    fn next_element_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<Option<T::Value>, DeError> {
        match self.0.next() {
            Some(n) => seed.deserialize(NodeDe(n)).map(Some).map_err(|e| e.at(n.pos)),
            None => Ok(None),
        }
    }
}

struct MapAccess<'a, I> {
    iter: I,
    value: Option<&'a Node>,
}

impl<'de, I: Iterator<Item = &'de (Node, Node)>> de::MapAccess<'de> for MapAccess<'de, I> {
    type Error = DeError;
    fn next_key_seed<K: DeserializeSeed<'de>>(&mut self, seed: K) -> Result<Option<K::Value>, DeError> {
        match self.iter.next() {
            Some((k, v)) => {
                self.value = Some(v);
                seed.deserialize(NodeDe(k)).map(Some).map_err(|e| e.at(k.pos))
            }
            None => Ok(None),
        }
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, DeError> {
        let v = self.value.take().expect("value after key");
        seed.deserialize(NodeDe(v)).map_err(|e| e.at(v.pos))
    }
}

struct EnumAccess<'a>(&'a (Node, Node));

impl<'de> de::EnumAccess<'de> for EnumAccess<'de> {
    type Error = DeError;
    type Variant = NodeDe<'de>;
    fn variant_seed<V: DeserializeSeed<'de>>(self, seed: V) -> Result<(V::Value, Self::Variant), DeError> {
        let (k, v) = self.0;
        let tag = seed.deserialize(NodeDe(k)).map_err(|e| e.at(k.pos))?;
        Ok((tag, NodeDe(v)))
    }
}

impl<'de> de::VariantAccess<'de> for NodeDe<'de> {
    type Error = DeError;
    fn unit_variant(self) -> Result<(), DeError> {
        Ok(())
    }
    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, seed: T) -> Result<T::Value, DeError> {
        seed.deserialize(self)
    }
    fn tuple_variant<V: Visitor<'de>>(self, _len: usize, visitor: V) -> Result<V::Value, DeError> {
        de::Deserializer::deserialize_seq(self, visitor)
    }
    fn struct_variant<V: Visitor<'de>>(self, fields: &'static [&'static str], visitor: V) -> Result<V::Value, DeError> {
        de::Deserializer::deserialize_struct(self, "", fields, visitor)
    }
}
