//! JSON Schemas of the payload types, generated from the types themselves, and the check that a
//! message matches its schema.
//!
//! [`json_schema_of`] runs a payload's `serde::Serialize` impl against a serializer that writes
//! the *shape* of the value instead of the value: a struct becomes an object schema with one
//! property per serialised field (all required, no others allowed), an array a fixed-length
//! array schema, an integer field an integer schema with its type's range, an `f64` a number, a
//! fixed text a string. porter's payloads are plain data of a fixed shape (no `Option`, no
//! variable-length sequence, no enum: codes are `u8`), so the shape of `T::default()` is the
//! shape of every `T`; a payload type that grew an `Option` or an enum would fail here with
//! [`SchemaError::Unsupported`] rather than get a wrong schema. `#[serde(skip)]` fields
//! (`_reserved`) are not serialised, so not in the schema either.
//!
//! [`validate`] checks a JSON value against the subset of JSON Schema the generator writes
//! (`type`, `properties`, `required`, `additionalProperties: false`, `items`, `minItems`,
//! `maxItems`, `minimum`, `maximum`). The recorder's tests and the replay run it on recorded
//! messages.

use serde::Serialize;
use serde::ser::{self, Impossible};
use serde_json::{Map, Value, json};

/// The JSON Schema dialect the schemas declare (draft-07: what Foxglove and most tools read).
pub const DIALECT: &str = "http://json-schema.org/draft-07/schema#";

/// Why a type has no schema.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SchemaError {
    /// The type serialises something whose shape is not fixed by its type.
    #[error("{what} at {path}: its JSON shape is not fixed by the type (no JSON Schema)")]
    Unsupported { what: &'static str, path: String },
    /// The elements of an array serialise to different shapes.
    #[error("array at {path}: its elements have different shapes")]
    MixedArray { path: String },
    /// serde's own error (a custom `Serialize` impl failed).
    #[error("{0}")]
    Custom(String),
}

impl ser::Error for SchemaError {
    fn custom<T: core::fmt::Display>(msg: T) -> Self {
        SchemaError::Custom(msg.to_string())
    }
}

/// The JSON Schema of `value`'s type: `title` and `description` at the top, the shape below.
pub fn json_schema_of<T: Serialize>(
    value: &T,
    title: &str,
    description: &str,
) -> Result<Value, SchemaError> {
    let mut schema = value.serialize(ShapeSerializer {
        path: String::from("$"),
    })?;
    if let Value::Object(m) = &mut schema {
        let mut top = Map::new();
        top.insert("$schema".into(), Value::from(DIALECT));
        top.insert("title".into(), Value::from(title));
        top.insert("description".into(), Value::from(description));
        top.append(m);
        schema = Value::Object(top);
    }
    Ok(schema)
}

fn integer(min: i128, max: Option<u64>) -> Value {
    let mut m = Map::new();
    m.insert("type".into(), Value::from("integer"));
    m.insert(
        "minimum".into(),
        if min >= 0 {
            Value::from(min as u64)
        } else {
            Value::from(min as i64)
        },
    );
    if let Some(max) = max {
        m.insert("maximum".into(), Value::from(max));
    }
    Value::Object(m)
}

/// Writes the shape of what is serialised (a JSON Schema), not the value.
struct ShapeSerializer {
    path: String,
}

impl ShapeSerializer {
    fn unsupported<T>(&self, what: &'static str) -> Result<T, SchemaError> {
        Err(SchemaError::Unsupported {
            what,
            path: self.path.clone(),
        })
    }
}

/// Collects the elements of an array (serde serialises `[T; N]` as a tuple).
struct ArrayShape {
    path: String,
    items: Vec<Value>,
}

/// Collects the fields of a struct.
struct StructShape {
    path: String,
    properties: Map<String, Value>,
    required: Vec<Value>,
}

impl ser::Serializer for ShapeSerializer {
    type Ok = Value;
    type Error = SchemaError;
    type SerializeSeq = ArrayShape;
    type SerializeTuple = ArrayShape;
    type SerializeTupleStruct = ArrayShape;
    type SerializeTupleVariant = Impossible<Value, SchemaError>;
    type SerializeMap = Impossible<Value, SchemaError>;
    type SerializeStruct = StructShape;
    type SerializeStructVariant = Impossible<Value, SchemaError>;

    fn serialize_bool(self, _: bool) -> Result<Value, SchemaError> {
        Ok(json!({"type": "boolean"}))
    }
    fn serialize_i8(self, _: i8) -> Result<Value, SchemaError> {
        Ok(integer(i8::MIN.into(), Some(i8::MAX as u64)))
    }
    fn serialize_i16(self, _: i16) -> Result<Value, SchemaError> {
        Ok(integer(i16::MIN.into(), Some(i16::MAX as u64)))
    }
    fn serialize_i32(self, _: i32) -> Result<Value, SchemaError> {
        Ok(integer(i32::MIN.into(), Some(i32::MAX as u64)))
    }
    fn serialize_i64(self, _: i64) -> Result<Value, SchemaError> {
        // The 64-bit bounds are left out: JSON readers that parse numbers as doubles would
        // round them.
        Ok(json!({"type": "integer"}))
    }
    fn serialize_u8(self, _: u8) -> Result<Value, SchemaError> {
        Ok(integer(0, Some(u8::MAX.into())))
    }
    fn serialize_u16(self, _: u16) -> Result<Value, SchemaError> {
        Ok(integer(0, Some(u16::MAX.into())))
    }
    fn serialize_u32(self, _: u32) -> Result<Value, SchemaError> {
        Ok(integer(0, Some(u32::MAX.into())))
    }
    fn serialize_u64(self, _: u64) -> Result<Value, SchemaError> {
        Ok(integer(0, None))
    }
    fn serialize_f32(self, _: f32) -> Result<Value, SchemaError> {
        Ok(json!({"type": "number"}))
    }
    fn serialize_f64(self, _: f64) -> Result<Value, SchemaError> {
        Ok(json!({"type": "number"}))
    }
    fn serialize_char(self, _: char) -> Result<Value, SchemaError> {
        Ok(json!({"type": "string", "minLength": 1, "maxLength": 1}))
    }
    fn serialize_str(self, _: &str) -> Result<Value, SchemaError> {
        Ok(json!({"type": "string"}))
    }
    fn serialize_bytes(self, _: &[u8]) -> Result<Value, SchemaError> {
        self.unsupported("a byte string")
    }
    fn serialize_none(self) -> Result<Value, SchemaError> {
        self.unsupported("an Option")
    }
    fn serialize_some<T: ?Sized + Serialize>(self, _: &T) -> Result<Value, SchemaError> {
        self.unsupported("an Option")
    }
    fn serialize_unit(self) -> Result<Value, SchemaError> {
        Ok(json!({"type": "null"}))
    }
    fn serialize_unit_struct(self, _: &'static str) -> Result<Value, SchemaError> {
        Ok(json!({"type": "null"}))
    }
    fn serialize_unit_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
    ) -> Result<Value, SchemaError> {
        self.unsupported("an enum")
    }
    fn serialize_newtype_struct<T: ?Sized + Serialize>(
        self,
        _: &'static str,
        value: &T,
    ) -> Result<Value, SchemaError> {
        value.serialize(self)
    }
    fn serialize_newtype_variant<T: ?Sized + Serialize>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &T,
    ) -> Result<Value, SchemaError> {
        self.unsupported("an enum")
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<ArrayShape, SchemaError> {
        // A sequence's length is not fixed by its type (a `Vec`): one sample's length would
        // become every sample's.
        self.unsupported("a variable-length sequence")
    }
    fn serialize_tuple(self, len: usize) -> Result<ArrayShape, SchemaError> {
        Ok(ArrayShape {
            path: self.path,
            items: Vec::with_capacity(len),
        })
    }
    fn serialize_tuple_struct(
        self,
        _: &'static str,
        len: usize,
    ) -> Result<ArrayShape, SchemaError> {
        self.serialize_tuple(len)
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, SchemaError> {
        self.unsupported("an enum")
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, SchemaError> {
        self.unsupported("a map")
    }
    fn serialize_struct(self, _: &'static str, len: usize) -> Result<StructShape, SchemaError> {
        Ok(StructShape {
            path: self.path,
            properties: Map::new(),
            required: Vec::with_capacity(len),
        })
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, SchemaError> {
        self.unsupported("an enum")
    }
}

impl ArrayShape {
    fn push<T: ?Sized + Serialize>(&mut self, value: &T) -> Result<(), SchemaError> {
        let path = format!("{}[{}]", self.path, self.items.len());
        self.items.push(value.serialize(ShapeSerializer { path })?);
        Ok(())
    }

    fn finish(self) -> Result<Value, SchemaError> {
        let n = self.items.len();
        let first = self.items.first().cloned().unwrap_or(json!({}));
        if self.items.iter().any(|i| *i != first) {
            return Err(SchemaError::MixedArray { path: self.path });
        }
        Ok(json!({"type": "array", "items": first, "minItems": n, "maxItems": n}))
    }
}

impl ser::SerializeSeq for ArrayShape {
    type Ok = Value;
    type Error = SchemaError;
    fn serialize_element<T: ?Sized + Serialize>(&mut self, value: &T) -> Result<(), SchemaError> {
        self.push(value)
    }
    fn end(self) -> Result<Value, SchemaError> {
        self.finish()
    }
}

impl ser::SerializeTuple for ArrayShape {
    type Ok = Value;
    type Error = SchemaError;
    fn serialize_element<T: ?Sized + Serialize>(&mut self, value: &T) -> Result<(), SchemaError> {
        self.push(value)
    }
    fn end(self) -> Result<Value, SchemaError> {
        self.finish()
    }
}

impl ser::SerializeTupleStruct for ArrayShape {
    type Ok = Value;
    type Error = SchemaError;
    fn serialize_field<T: ?Sized + Serialize>(&mut self, value: &T) -> Result<(), SchemaError> {
        self.push(value)
    }
    fn end(self) -> Result<Value, SchemaError> {
        self.finish()
    }
}

impl ser::SerializeStruct for StructShape {
    type Ok = Value;
    type Error = SchemaError;
    fn serialize_field<T: ?Sized + Serialize>(
        &mut self,
        key: &'static str,
        value: &T,
    ) -> Result<(), SchemaError> {
        let path = format!("{}.{key}", self.path);
        let shape = value.serialize(ShapeSerializer { path })?;
        self.properties.insert(key.to_owned(), shape);
        self.required.push(Value::from(key));
        Ok(())
    }
    fn skip_field(&mut self, _: &'static str) -> Result<(), SchemaError> {
        Ok(())
    }
    fn end(self) -> Result<Value, SchemaError> {
        Ok(json!({
            "type": "object",
            "properties": self.properties,
            "required": self.required,
            "additionalProperties": false,
        }))
    }
}

/// Checks `value` against `schema` (the subset [`json_schema_of`] writes). `Err` names the
/// first place that does not match, as a path from `$`.
pub fn validate(schema: &Value, value: &Value) -> Result<(), String> {
    validate_at(schema, value, "$")
}

fn type_matches(ty: &str, v: &Value) -> bool {
    match ty {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "boolean" => v.is_boolean(),
        "null" => v.is_null(),
        "number" => v.is_number(),
        "integer" => v.is_u64() || v.is_i64(),
        _ => false,
    }
}

fn validate_at(schema: &Value, v: &Value, path: &str) -> Result<(), String> {
    let Some(s) = schema.as_object() else {
        return Err(format!("{path}: the schema is not an object"));
    };
    match s.get("type") {
        Some(Value::String(t)) if !type_matches(t, v) => {
            return Err(format!("{path}: expected {t}, got {v}"));
        }
        Some(Value::Array(ts))
            if !ts
                .iter()
                .any(|t| t.as_str().is_some_and(|t| type_matches(t, v))) =>
        {
            return Err(format!("{path}: expected one of {ts:?}, got {v}"));
        }
        _ => {}
    }
    if let Some(min) = s.get("minimum").and_then(Value::as_f64)
        && v.as_f64().is_some_and(|x| x < min)
    {
        return Err(format!("{path}: {v} is below the minimum {min}"));
    }
    if let Some(max) = s.get("maximum").and_then(Value::as_f64)
        && v.as_f64().is_some_and(|x| x > max)
    {
        return Err(format!("{path}: {v} is above the maximum {max}"));
    }
    if let Value::Object(obj) = v {
        let props = s.get("properties").and_then(Value::as_object);
        if let Some(required) = s.get("required").and_then(Value::as_array) {
            for key in required.iter().filter_map(Value::as_str) {
                if !obj.contains_key(key) {
                    return Err(format!("{path}: property {key} is missing"));
                }
            }
        }
        for (key, value) in obj {
            match props.and_then(|p| p.get(key)) {
                Some(sub) => validate_at(sub, value, &format!("{path}.{key}"))?,
                None => {
                    if s.get("additionalProperties") == Some(&Value::Bool(false)) {
                        return Err(format!("{path}: property {key} is not in the schema"));
                    }
                }
            }
        }
    }
    if let Value::Array(items) = v {
        let n = items.len() as u64;
        if let Some(min) = s.get("minItems").and_then(Value::as_u64)
            && n < min
        {
            return Err(format!("{path}: {n} items, at least {min} expected"));
        }
        if let Some(max) = s.get("maxItems").and_then(Value::as_u64)
            && n > max
        {
            return Err(format!("{path}: {n} items, at most {max} expected"));
        }
        if let Some(item) = s.get("items") {
            for (i, x) in items.iter().enumerate() {
                validate_at(item, x, &format!("{path}[{i}]"))?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize, Default)]
    struct Inner {
        a: [f64; 3],
        code: u8,
    }

    #[derive(Serialize, Default)]
    struct Outer {
        stamp: u64,
        inner: Inner,
        text: String,
        #[serde(skip)]
        _reserved: [u8; 4],
        pair: [Inner; 2],
    }

    #[test]
    fn schema_follows_the_type() {
        let s = json_schema_of(&Outer::default(), "Outer", "a test").unwrap();
        assert_eq!(s["title"], "Outer");
        assert_eq!(s["$schema"], DIALECT);
        assert_eq!(s["required"], json!(["stamp", "inner", "text", "pair"]));
        assert_eq!(s["additionalProperties"], false);
        assert_eq!(
            s["properties"]["stamp"],
            json!({"type": "integer", "minimum": 0})
        );
        let inner = &s["properties"]["inner"];
        assert_eq!(
            inner["properties"]["a"],
            json!({"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3})
        );
        assert_eq!(
            inner["properties"]["code"],
            json!({"type": "integer", "minimum": 0, "maximum": 255})
        );
        assert_eq!(s["properties"]["pair"]["items"], *inner);
        assert!(s["properties"].get("_reserved").is_none());
    }

    #[test]
    fn unfixed_shapes_are_refused() {
        #[derive(Serialize)]
        struct WithOption {
            x: Option<f64>,
        }
        #[derive(Serialize)]
        struct WithVec {
            x: Vec<f64>,
        }
        let e = json_schema_of(&WithOption { x: None }, "t", "").unwrap_err();
        assert!(
            matches!(e, SchemaError::Unsupported { ref path, .. } if path == "$.x"),
            "{e}"
        );
        assert!(json_schema_of(&WithVec { x: vec![] }, "t", "").is_err());
    }

    #[test]
    fn validation_catches_every_kind_of_mismatch() {
        let s = json_schema_of(&Outer::default(), "Outer", "").unwrap();
        let good = serde_json::to_value(Outer {
            stamp: 7,
            text: "x".into(),
            ..Outer::default()
        })
        .unwrap();
        assert_eq!(validate(&s, &good), Ok(()));
        let bad = |f: &dyn Fn(&mut Value)| {
            let mut v = good.clone();
            f(&mut v);
            validate(&s, &v).unwrap_err()
        };
        assert!(bad(&|v| v["extra"] = json!(1)).contains("extra is not in the schema"));
        assert!(
            bad(&|v| {
                v.as_object_mut().unwrap().remove("text");
            })
            .contains("text is missing")
        );
        assert!(bad(&|v| v["stamp"] = json!(1.5)).contains("$.stamp: expected integer"));
        assert!(bad(&|v| v["inner"]["code"] = json!(300)).contains("above the maximum"));
        assert!(bad(&|v| v["inner"]["a"] = json!([1.0, 2.0])).contains("2 items"));
        assert!(bad(&|v| v["pair"][1]["a"][2] = json!("x")).contains("$.pair[1].a[2]"));
        // A non-finite f64 is written as null by serde_json: it does not validate.
        assert!(bad(&|v| v["inner"]["a"][0] = Value::Null).contains("expected number"));
    }
}
