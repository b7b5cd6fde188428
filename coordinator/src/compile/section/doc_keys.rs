//! Every key a campaign file may hold is named in `docs/campaign-file.md`: [`TABLES`] lists every table of the file
//! with its type, and the test fails naming each key the document does not mention.
//!
//! The keys come from serde itself, with no macro per struct: a derived `Deserialize` of a struct with named fields
//! calls `deserialize_struct(name, FIELDS, visitor)`, and [`Fields`] is a deserializer that keeps `FIELDS` and
//! stops there. Enums are not walked, because no enum in a campaign file holds keys: each is a value (unit
//! variants such as `preset = "fast"`, or untagged scalars such as `jobs = 3` / `"each"` and `command = "..."` /
//! `[...]`). Were a table ever to take an internally tagged or untagged enum of tables, list each variant's struct
//! in [`TABLES`] (and the tag as a key of its own).

use super::*;
use cacti_core::learn::{BcConfig, MocoConfig};
use cacti_core::params::{DemoKeys, FineTuneParams};
use cacti_core::recipe::ExpertConfig;
use serde::de::{self, Deserialize, Deserializer, Visitor};

/// A deserializer that records the field names of the struct asked for, then fails.
struct Fields(&'static [&'static str]);

impl<'de> Deserializer<'de> for &mut Fields {
    type Error = de::value::Error;

    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
        Err(de::Error::custom("not a struct with named fields"))
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        fields: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, Self::Error> {
        self.0 = fields;
        Err(de::Error::custom("recorded"))
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit
        unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
    }
}

/// The keys of a table's type.
fn keys<T: for<'de> Deserialize<'de>>() -> &'static [&'static str] {
    let mut f = Fields(&[]);
    let _ = T::deserialize(&mut f);
    f.0
}

/// Every table a campaign file may hold, as its header is written, and its keys. A new section needs its line here
/// (the test checks the top-level ones against `CampaignFile`); so does a new sub-table of a section.
const TABLES: &[(&str, fn() -> &'static [&'static str])] = &[
    ("[campaign]", keys::<CampaignSection>),
    ("[storage]", keys::<StorageSection>),
    ("[retry]", keys::<RetrySection>),
    ("[collect]", keys::<CollectSection>),
    ("[collect.npg]", keys::<ExpertConfig>),
    ("[collect.keys]", keys::<DemoKeys>),
    ("[augment]", keys::<AugmentSection>),
    ("[compress]", keys::<CompressSection>),
    ("[[compress.encoders]]", keys::<EncoderSection>),
    ("[compress.encoders.moco]", keys::<MocoConfig>),
    ("[train]", keys::<TrainSection>),
    ("[train.bc]", keys::<BcConfig>), // and each variant's own `bc`
    ("[[train.variants]]", keys::<VariantSection>),
    ("[train.variants.fine_tune]", keys::<FineTuneParams>),
    ("[eval]", keys::<EvalSection>),
    ("[bench]", keys::<BenchSection>),
    ("[[bench.stages]]", keys::<BenchStage>),
    ("[[exec]]", keys::<ExecSection>),
    ("[exec.gate]", keys::<GateSection>),
];

#[test]
fn every_campaign_key_is_in_docs_campaign_file_md() {
    let doc = include_str!(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/campaign-file.md"
    ));
    // a key is mentioned as `key`, as `key = ...`, or as the last part of a table header (`[train.bc]`)
    let named = |k: &str| {
        doc.contains(&format!("`{k}`"))
            || doc.contains(&format!("`{k} ="))
            || doc.contains(&format!(".{k}]"))
    };
    for section in keys::<CampaignFile>() {
        let listed = TABLES
            .iter()
            .any(|(t, _)| *t == format!("[{section}]") || *t == format!("[[{section}]]"));
        assert!(
            listed,
            "section `{section}` of CampaignFile is not in TABLES"
        );
    }
    let mut missing = Vec::new();
    for (table, fields) in TABLES {
        assert!(
            !fields().is_empty(),
            "{table}: not a struct with named fields"
        );
        for k in fields().iter().copied().filter(|k| !named(k)) {
            missing.push(format!("{table} {k}"));
        }
    }
    assert!(
        missing.is_empty(),
        "keys the parser accepts that docs/campaign-file.md does not mention:\n  {}",
        missing.join("\n  ")
    );
}
