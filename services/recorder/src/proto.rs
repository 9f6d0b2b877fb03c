//! occ's own recorded messages: hand-written prost structs matching `proto/occ/*.proto`, and
//! their schemas as `FileDescriptorSet`s built with `prost-types` (no protoc, no build script).
//!
//! A test parses the `.proto` files and checks that every message, field name, number, type
//! and label agrees with the descriptors built here, so the two cannot drift apart.

use std::borrow::Cow;

use foxglove::Schema;
use prost::Message as _;
use prost::bytes::BufMut;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

/// The protobuf package of occ's messages.
pub const PACKAGE: &str = "occ";
/// Schema name of [`ForecastMetrics`] (topic `/occ/metrics`).
pub const FORECAST_METRICS_SCHEMA: &str = "occ.ForecastMetrics";
/// Schema name of [`PlanLatency`] (topic `/occ/latency`).
pub const PLAN_LATENCY_SCHEMA: &str = "occ.PlanLatency";
/// The file name of the metrics schema, as in `proto/`.
pub const METRICS_PROTO_FILE: &str = "occ/metrics.proto";
/// The file name of the latency schema, as in `proto/`.
pub const LATENCY_PROTO_FILE: &str = "occ/latency.proto";

/// `occ.HorizonMetrics`: the freespace metrics of one horizon.
#[derive(Clone, PartialEq, prost::Message)]
pub struct HorizonMetrics {
    /// Time after the present sweep, milliseconds.
    #[prost(uint32, tag = "1")]
    pub horizon_ms: u32,
    /// Binary cross-entropy.
    #[prost(float, tag = "2")]
    pub bce: f32,
    /// F1 score.
    #[prost(float, tag = "3")]
    pub f1: f32,
    /// Average precision.
    #[prost(float, tag = "4")]
    pub ap: f32,
    /// Relative error of the expected distance.
    #[prost(float, tag = "5")]
    pub abs_rel: f32,
    /// F1 with each occupancy-logit offset -4 ... +4 (steps of 0.25 within ±2, of 0.5 beyond) added (empty when not computed).
    #[prost(float, repeated, tag = "6")]
    pub f1_curve: Vec<f32>,
}

/// `occ.ForecastMetrics`: one evaluated forecast, or the run summary.
#[derive(Clone, PartialEq, prost::Message)]
pub struct ForecastMetrics {
    /// Lineage: the present sweep of the evaluated forecast.
    #[prost(uint64, tag = "1")]
    pub sweep_id: u64,
    /// Sensor (log) time of that sweep, nanoseconds.
    #[prost(int64, tag = "2")]
    pub sensor_time_ns: i64,
    /// The run summary (rows are run means).
    #[prost(bool, tag = "3")]
    pub summary: bool,
    /// One entry per horizon.
    #[prost(message, repeated, tag = "4")]
    pub horizons: Vec<HorizonMetrics>,
    /// Evaluated on a thinned set of rays (the real-time critic was behind).
    #[prost(bool, tag = "5")]
    pub thinned: bool,
}

/// `occ.PlanLatency`: the latency of one plan, from host-monotonic stamps.
#[derive(Clone, PartialEq, prost::Message)]
pub struct PlanLatency {
    /// Lineage: the sweep the plan derives from.
    #[prost(uint64, tag = "1")]
    pub sweep_id: u64,
    /// Sensor (log) time of that sweep, nanoseconds.
    #[prost(int64, tag = "2")]
    pub sensor_time_ns: i64,
    /// Plan publish time minus sweep ingest time, milliseconds.
    #[prost(double, tag = "3")]
    pub sweep_to_plan_ms: f64,
    /// Forecast publish time minus sweep ingest time, milliseconds (NaN if unknown).
    #[prost(double, tag = "4")]
    pub sweep_to_forecast_ms: f64,
}

/// One field of a message definition: the table the descriptors are built from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldDef {
    /// Field name (snake_case, as in the `.proto`).
    pub name: &'static str,
    /// Field number.
    pub number: i32,
    /// Scalar type, or [`Type::Message`].
    pub ty: Type,
    /// `repeated`.
    pub repeated: bool,
    /// The message type's name within [`PACKAGE`], for [`Type::Message`] fields.
    pub message: Option<&'static str>,
}

const fn scalar(name: &'static str, number: i32, ty: Type) -> FieldDef {
    FieldDef {
        name,
        number,
        ty,
        repeated: false,
        message: None,
    }
}

/// `occ.HorizonMetrics` fields.
pub const HORIZON_METRICS_FIELDS: &[FieldDef] = &[
    scalar("horizon_ms", 1, Type::Uint32),
    scalar("bce", 2, Type::Float),
    scalar("f1", 3, Type::Float),
    scalar("ap", 4, Type::Float),
    scalar("abs_rel", 5, Type::Float),
    FieldDef {
        name: "f1_curve",
        number: 6,
        ty: Type::Float,
        repeated: true,
        message: None,
    },
];

/// `occ.ForecastMetrics` fields.
pub const FORECAST_METRICS_FIELDS: &[FieldDef] = &[
    scalar("sweep_id", 1, Type::Uint64),
    scalar("sensor_time_ns", 2, Type::Int64),
    scalar("summary", 3, Type::Bool),
    FieldDef {
        name: "horizons",
        number: 4,
        ty: Type::Message,
        repeated: true,
        message: Some("HorizonMetrics"),
    },
    scalar("thinned", 5, Type::Bool),
];

/// `occ.PlanLatency` fields.
pub const PLAN_LATENCY_FIELDS: &[FieldDef] = &[
    scalar("sweep_id", 1, Type::Uint64),
    scalar("sensor_time_ns", 2, Type::Int64),
    scalar("sweep_to_plan_ms", 3, Type::Double),
    scalar("sweep_to_forecast_ms", 4, Type::Double),
];

/// protoc's `json_name`: lowerCamelCase of the field name.
fn json_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.extend(c.to_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

fn message_descriptor(name: &str, fields: &[FieldDef]) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.to_string()),
        field: fields
            .iter()
            .map(|f| FieldDescriptorProto {
                name: Some(f.name.to_string()),
                number: Some(f.number),
                label: Some(if f.repeated {
                    Label::Repeated
                } else {
                    Label::Optional
                } as i32),
                r#type: Some(f.ty as i32),
                type_name: f.message.map(|m| format!(".{PACKAGE}.{m}")),
                json_name: Some(json_name(f.name)),
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    }
}

fn file_descriptor(file: &str, messages: &[(&str, &[FieldDef])]) -> FileDescriptorSet {
    FileDescriptorSet {
        file: vec![FileDescriptorProto {
            name: Some(file.to_string()),
            package: Some(PACKAGE.to_string()),
            message_type: messages
                .iter()
                .map(|(name, fields)| message_descriptor(name, fields))
                .collect(),
            syntax: Some("proto3".to_string()),
            ..Default::default()
        }],
    }
}

/// The `FileDescriptorSet` of `proto/occ/metrics.proto`.
pub fn metrics_descriptor_set() -> FileDescriptorSet {
    file_descriptor(
        METRICS_PROTO_FILE,
        &[
            ("HorizonMetrics", HORIZON_METRICS_FIELDS),
            ("ForecastMetrics", FORECAST_METRICS_FIELDS),
        ],
    )
}

/// The `FileDescriptorSet` of `proto/occ/latency.proto`.
pub fn latency_descriptor_set() -> FileDescriptorSet {
    file_descriptor(LATENCY_PROTO_FILE, &[("PlanLatency", PLAN_LATENCY_FIELDS)])
}

fn schema(name: &str, set: &FileDescriptorSet) -> Schema {
    Schema::new(name, "protobuf", Cow::Owned(set.encode_to_vec()))
}

impl foxglove::Encode for ForecastMetrics {
    type Error = prost::EncodeError;

    fn get_schema() -> Option<Schema> {
        Some(schema(FORECAST_METRICS_SCHEMA, &metrics_descriptor_set()))
    }

    fn get_message_encoding() -> String {
        "protobuf".to_string()
    }

    fn encode(&self, buf: &mut impl BufMut) -> Result<(), prost::EncodeError> {
        prost::Message::encode(self, buf)
    }

    fn encoded_len(&self) -> Option<usize> {
        Some(prost::Message::encoded_len(self))
    }
}

impl foxglove::Encode for PlanLatency {
    type Error = prost::EncodeError;

    fn get_schema() -> Option<Schema> {
        Some(schema(PLAN_LATENCY_SCHEMA, &latency_descriptor_set()))
    }

    fn get_message_encoding() -> String {
        "protobuf".to_string()
    }

    fn encode(&self, buf: &mut impl BufMut) -> Result<(), prost::EncodeError> {
        prost::Message::encode(self, buf)
    }

    fn encoded_len(&self) -> Option<usize> {
        Some(prost::Message::encoded_len(self))
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use foxglove::Encode;

    use super::*;

    const METRICS_PROTO: &str = include_str!("../../../proto/occ/metrics.proto");
    const LATENCY_PROTO: &str = include_str!("../../../proto/occ/latency.proto");

    /// What a `.proto` file of the simple kind in `proto/occ` declares.
    #[derive(Debug, Default)]
    struct ProtoFile {
        syntax: String,
        package: String,
        /// Message name -> (field name, number, type word, repeated), in file order.
        messages: BTreeMap<String, Vec<(String, i32, String, bool)>>,
        order: Vec<String>,
    }

    /// Parses `syntax`, `package` and flat `message` blocks with `[repeated] type name = N;`
    /// fields; `//` comments are ignored. Anything else fails the test.
    fn parse_proto(text: &str) -> ProtoFile {
        let mut tokens = Vec::new();
        for line in text.lines() {
            let code = line.split("//").next().unwrap_or("");
            let spaced = code
                .replace('{', " { ")
                .replace('}', " } ")
                .replace('=', " = ")
                .replace(';', " ; ");
            tokens.extend(spaced.split_whitespace().map(str::to_string));
        }
        let mut file = ProtoFile::default();
        let mut it = tokens.into_iter().peekable();
        let expect = |it: &mut std::iter::Peekable<std::vec::IntoIter<String>>, want: &str| {
            assert_eq!(it.next().as_deref(), Some(want));
        };
        while let Some(tok) = it.next() {
            match tok.as_str() {
                "syntax" => {
                    expect(&mut it, "=");
                    file.syntax = it.next().unwrap().trim_matches('"').to_string();
                    expect(&mut it, ";");
                }
                "package" => {
                    file.package = it.next().unwrap();
                    expect(&mut it, ";");
                }
                "message" => {
                    let name = it.next().unwrap();
                    expect(&mut it, "{");
                    let mut fields = Vec::new();
                    loop {
                        let mut word = it.next().unwrap();
                        if word == "}" {
                            break;
                        }
                        let repeated = word == "repeated";
                        if repeated {
                            word = it.next().unwrap();
                        }
                        let field = it.next().unwrap();
                        expect(&mut it, "=");
                        let number: i32 = it.next().unwrap().parse().unwrap();
                        expect(&mut it, ";");
                        fields.push((field, number, word, repeated));
                    }
                    file.order.push(name.clone());
                    file.messages.insert(name, fields);
                }
                other => panic!("unexpected token {other:?} in a .proto file"),
            }
        }
        file
    }

    fn scalar_type(word: &str) -> Option<Type> {
        Some(match word {
            "double" => Type::Double,
            "float" => Type::Float,
            "int64" => Type::Int64,
            "uint64" => Type::Uint64,
            "int32" => Type::Int32,
            "uint32" => Type::Uint32,
            "bool" => Type::Bool,
            "string" => Type::String,
            "bytes" => Type::Bytes,
            _ => return None,
        })
    }

    /// The descriptor, as a reader decodes it from the schema bytes, matches the `.proto` text.
    fn assert_matches(text: &str, file_name: &str, schema: &Schema) {
        let proto = parse_proto(text);
        assert_eq!(schema.encoding, "protobuf");
        let set = FileDescriptorSet::decode(schema.data.as_ref()).unwrap();
        assert_eq!(set.file.len(), 1);
        let file = &set.file[0];
        assert_eq!(file.name(), file_name);
        assert_eq!(file.package(), proto.package);
        assert_eq!(file.syntax(), proto.syntax);
        let names: Vec<&str> = file.message_type.iter().map(|m| m.name()).collect();
        assert_eq!(names, proto.order);
        for message in &file.message_type {
            let want = &proto.messages[message.name()];
            assert_eq!(message.field.len(), want.len(), "{}", message.name());
            for (got, (name, number, word, repeated)) in message.field.iter().zip(want) {
                assert_eq!(got.name(), name);
                assert_eq!(got.number(), *number, "{name}");
                let label = if *repeated {
                    Label::Repeated
                } else {
                    Label::Optional
                };
                assert_eq!(got.label(), label, "{name}");
                match scalar_type(word) {
                    Some(ty) => {
                        assert_eq!(got.r#type(), ty, "{name}");
                        assert!(got.type_name.is_none(), "{name}");
                    }
                    None => {
                        assert_eq!(got.r#type(), Type::Message, "{name}");
                        assert!(proto.messages.contains_key(word), "{word} is not declared");
                        assert_eq!(got.type_name(), format!(".{}.{word}", proto.package));
                    }
                }
            }
        }
        // the schema name is a message of this file
        let (package, message) = schema.name.split_once('.').unwrap();
        assert_eq!(package, proto.package);
        assert!(proto.messages.contains_key(message));
    }

    #[test]
    fn metrics_descriptor_matches_metrics_proto() {
        let schema = ForecastMetrics::get_schema().unwrap();
        assert_eq!(schema.name, FORECAST_METRICS_SCHEMA);
        assert_matches(METRICS_PROTO, METRICS_PROTO_FILE, &schema);
    }

    #[test]
    fn latency_descriptor_matches_latency_proto() {
        let schema = PlanLatency::get_schema().unwrap();
        assert_eq!(schema.name, PLAN_LATENCY_SCHEMA);
        assert_matches(LATENCY_PROTO, LATENCY_PROTO_FILE, &schema);
    }

    #[test]
    fn json_names_are_lower_camel_case() {
        assert_eq!(json_name("sweep_to_plan_ms"), "sweepToPlanMs");
        assert_eq!(json_name("f1"), "f1");
    }

    #[test]
    fn messages_round_trip_through_protobuf() {
        let m = ForecastMetrics {
            sweep_id: 7,
            sensor_time_ns: 700_000_000,
            summary: true,
            horizons: vec![HorizonMetrics {
                horizon_ms: 500,
                bce: 0.25,
                f1: 0.5,
                ap: 0.75,
                abs_rel: 0.125,
                f1_curve: vec![0.25, 0.5],
            }],
            thinned: true,
        };
        let bytes = m.encode_to_vec();
        assert_eq!(ForecastMetrics::decode(bytes.as_slice()).unwrap(), m);
        let l = PlanLatency {
            sweep_id: 3,
            sensor_time_ns: 300,
            sweep_to_plan_ms: 12.5,
            sweep_to_forecast_ms: 8.0,
        };
        assert_eq!(
            PlanLatency::decode(l.encode_to_vec().as_slice()).unwrap(),
            l
        );
    }
}
