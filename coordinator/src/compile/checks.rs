//! Small checks the stages share: names of the campaign's own, recipe overrides from a TOML table, and artifact
//! store URLs.

/// Checks that an artifact store URL has a scheme this system can open.
pub fn validate_store_url(url: &str) -> Result<(), String> {
    let parsed = url::Url::parse(url).map_err(|e| format!("`{url}` is not a URL: {e}"))?;
    match parsed.scheme() {
        "file" | "memory" | "s3" => Ok(()),
        other => Err(format!(
            "scheme `{other}` is not supported: use file://, s3:// or memory://"
        )),
    }
}

/// A name of the campaign's own (an encoder, a variant): letters, digits, `-` and `_`.
pub fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
}

/// A recipe struct with the fields of a TOML table replaced: an unknown field or a value of the wrong type is an
/// error naming the field (the struct's own `validate` then checks the values).
pub fn with_overrides<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: &T,
    table: &toml::Table,
) -> Result<T, (Option<String>, String)> {
    let mut obj = match serde_json::to_value(base) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => return Err((None, "recipe is not a table".into())),
    };
    for (key, value) in table {
        // a field the base leaves out of its serialization (at its default) is known if the type takes it
        let takes = || {
            let mut one = obj.clone();
            serde_json::to_value(value).ok().is_some_and(|v| {
                one.insert(key.clone(), v);
                serde_json::from_value::<T>(serde_json::Value::Object(one)).is_ok()
            })
        };
        if !obj.contains_key(key) && !takes() {
            let mut known: Vec<&str> = obj.keys().map(String::as_str).collect();
            known.sort_unstable();
            return Err((
                Some(key.clone()),
                format!("unknown field (known: {})", known.join(", ")),
            ));
        }
        let v = serde_json::to_value(value).map_err(|e| (Some(key.clone()), e.to_string()))?;
        let mut one = obj.clone();
        one.insert(key.clone(), v.clone());
        if let Err(e) = serde_json::from_value::<T>(serde_json::Value::Object(one)) {
            return Err((Some(key.clone()), e.to_string()));
        }
        obj.insert(key.clone(), v);
    }
    serde_json::from_value(serde_json::Value::Object(obj)).map_err(|e| (None, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::with_overrides;
    use cacti_core::learn::BcConfig;

    #[test]
    fn an_override_may_name_a_field_the_defaults_leave_out_and_an_unknown_one_is_refused() {
        // `embedding_noise` is not serialized at its default (0), so job keys stay as they were without it
        let base = BcConfig::default();
        assert!(
            !serde_json::to_string(&base)
                .unwrap()
                .contains("embedding_noise")
        );
        let t: toml::Table = toml::from_str("embedding_noise = 0.5\nepochs = 3").unwrap();
        let c = with_overrides(&base, &t).unwrap();
        assert_eq!((c.embedding_noise, c.epochs), (0.5, 3));
        let t: toml::Table = toml::from_str("embedding_nois = 0.5").unwrap();
        let (field, msg) = with_overrides(&base, &t).unwrap_err();
        assert_eq!(field.as_deref(), Some("embedding_nois"));
        assert!(
            msg.contains("unknown field") && msg.contains("epochs"),
            "{msg}"
        );
    }
}
