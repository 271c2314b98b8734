//! Checks that an MCAP channel's schema data describes an `ope.v1.Step` we can decode.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::FileDescriptorSet;

/// The fields of `ope.v1.Step` this crate reads: number, name, type, repeated.
const STEP_FIELDS: [(i32, &str, Type, bool); 9] = [
    (1, "episode_id", Type::String, false),
    (2, "t", Type::Uint32, false),
    (3, "observation", Type::Float, true),
    (4, "action", Type::Float, true),
    (5, "reward", Type::Float, false),
    (6, "next_observation", Type::Float, true),
    (7, "terminal", Type::Bool, false),
    (8, "truncated", Type::Bool, false),
    (9, "behavior_log_prob", Type::Double, false),
];

/// `Ok` when `data` is a `FileDescriptorSet` defining message `Step` in package `ope.v1` whose
/// fields 1–9, where present, have the types of `step.proto` (other fields are skipped on decode).
pub(crate) fn check_step_descriptor(data: &[u8]) -> Result<(), String> {
    let set = FileDescriptorSet::decode(data).map_err(|e| format!("not a FileDescriptorSet ({e})"))?;
    let step = set
        .file
        .iter()
        .filter(|f| f.package() == "ope.v1")
        .flat_map(|f| &f.message_type)
        .find(|m| m.name() == "Step")
        .ok_or("it does not define message `ope.v1.Step`")?;
    for field in &step.field {
        let Some(&(number, name, ty, repeated)) = STEP_FIELDS.iter().find(|f| f.0 == field.number()) else {
            continue;
        };
        let is_repeated = field.label() == Label::Repeated;
        if field.r#type() != ty || is_repeated != repeated {
            return Err(format!(
                "field {number} (`{name}`) must be {}{}, found {}{} `{}`",
                if repeated { "repeated " } else { "" },
                ty.as_str_name(),
                if is_repeated { "repeated " } else { "" },
                field.r#type().as_str_name(),
                field.name()
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto};

    #[test]
    fn accepts_the_generated_descriptor() {
        check_step_descriptor(ope_proto::STEP_FILE_DESCRIPTOR_SET).unwrap();
    }

    #[test]
    fn rejects_wrong_types_and_missing_message() {
        assert!(check_step_descriptor(b"\xff\xff").unwrap_err().contains("not a FileDescriptorSet"));
        assert!(check_step_descriptor(&[]).unwrap_err().contains("does not define"));
        let field = FieldDescriptorProto {
            name: Some("reward".into()),
            number: Some(5),
            r#type: Some(Type::Double as i32),
            label: Some(Label::Optional as i32),
            ..Default::default()
        };
        let set = FileDescriptorSet {
            file: vec![FileDescriptorProto {
                package: Some("ope.v1".into()),
                message_type: vec![DescriptorProto {
                    name: Some("Step".into()),
                    field: vec![field],
                    ..Default::default()
                }],
                ..Default::default()
            }],
        };
        let err = check_step_descriptor(&set.encode_to_vec()).unwrap_err();
        assert!(err.contains("field 5 (`reward`) must be TYPE_FLOAT"), "{err}");
    }
}
