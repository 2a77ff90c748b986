//! Serde's and the standard parsers' refusals in the API's own words: what the field must be and
//! what it got, without Rust's type names (`usize`, `i64`, `Some(…)`, `enum`).

/// A serde data error about `field` (a dotted path) as "<leaf> must be …, got …" where it has one
/// of serde's standard forms; other messages (our own deserializers') are kept as they are.
pub fn serde_message(field: &str, msg: &str) -> String {
    let msg = strip_position(msg);
    let leaf = field.rsplit('.').next().unwrap_or(field);
    let phrase = if let Some(rest) = msg
        .strip_prefix("invalid type: ")
        .or_else(|| msg.strip_prefix("invalid value: "))
    {
        match rest.split_once(", expected ") {
            Some((got, want)) => format!("must be {}, got {}", expected(want), unexpected(got)),
            None => rest.to_owned(),
        }
    } else if let Some(rest) = msg.strip_prefix("invalid length ") {
        match rest.split_once(", expected ") {
            Some((n, want)) => format!("must be {}, got {n} values", expected(want)),
            None => msg.to_owned(),
        }
    } else if let Some(rest) = msg.strip_prefix("unknown variant ") {
        match rest.split_once(", expected ") {
            Some((got, want)) => format!("must be {}, got {got}", one_of(want)),
            None => format!("{rest} is not a value it takes"),
        }
    } else if msg.starts_with("unknown field ") || msg.starts_with("missing field ") {
        return fields_message(msg);
    } else {
        // Our own deserializers' messages already say what the field takes.
        return msg.to_owned();
    };
    format!("{leaf} {phrase}")
}

/// "unknown field `x`, expected one of …" and "missing field `x`", kept at the parent's path by
/// serde, told as the field's own.
fn fields_message(msg: &str) -> String {
    if let Some(rest) = msg.strip_prefix("missing field ") {
        return format!("{rest} is required");
    }
    let rest = msg.strip_prefix("unknown field ").unwrap_or(msg);
    match rest.split_once(", expected ") {
        Some((got, want)) => format!("{got} is not a field here: it takes {}", one_of(want)),
        None => match rest.split_once(", there are no fields") {
            Some((got, _)) => format!("{got} is not a field here: it takes none"),
            None => format!("{rest} is not a field here"),
        },
    }
}

/// serde_json's " at line 1 column 40": the field's path says where.
fn strip_position(msg: &str) -> &str {
    match msg.rfind(" at line ") {
        Some(at) if msg[at..].contains(" column ") => &msg[..at],
        _ => msg,
    }
}

/// "one of `a`, `b`" and "`a` or `b`" as the API says them.
fn one_of(want: &str) -> String {
    want.strip_prefix("one of ")
        .map_or_else(|| want.to_owned(), |list| format!("one of {list}"))
}

/// What serde expected, in words: a type name or serde's own phrase.
fn expected(want: &str) -> String {
    let want = want.trim();
    if let Some(words) = type_words(want) {
        return words.to_owned();
    }
    let words = match want {
        "a boolean" => "true or false",
        "a sequence" => "a list",
        "a map" => "an object",
        "string or map" => "a string or an object",
        "unit" => "null",
        "a single character" => "one character",
        _ if want.starts_with("struct ")
            || want.starts_with("internally tagged enum ")
            || want.starts_with("adjacently tagged enum ")
            || want.starts_with("struct variant ") =>
        {
            "an object"
        }
        _ if want.starts_with("enum ") => "one of the values listed in docs/API.md",
        _ => {
            if let Some(n) = want
                .strip_prefix("a tuple of size ")
                .or_else(|| want.strip_prefix("an array of length "))
            {
                return format!("a list of {n} values");
            }
            if let Some(n) = want
                .strip_prefix("tuple struct ")
                .and_then(|rest| rest.split(" with ").nth(1))
            {
                return format!("a list of {} values", n.trim_end_matches(" elements"));
            }
            return want.to_owned();
        }
    };
    words.to_owned()
}

/// A Rust number type's name in words, if it is one.
pub fn type_words(name: &str) -> Option<&'static str> {
    Some(match name {
        "usize" | "u64" | "u32" | "u16" | "u8" | "u128" => "a whole number ≥ 0",
        "isize" | "i64" | "i32" | "i16" | "i8" | "i128" => "a whole number",
        "f64" | "f32" => "a number",
        "bool" => "true or false",
        "String" | "str" | "&str" => "a string",
        _ => return None,
    })
}

/// What serde got, in words: "integer `-5`" is -5, "string \"a\"" the string "a".
fn unexpected(got: &str) -> String {
    let got = got.trim();
    for prefix in ["integer ", "floating point ", "boolean ", "char "] {
        if let Some(v) = got.strip_prefix(prefix) {
            return v.trim_matches('`').to_owned();
        }
    }
    if let Some(v) = got.strip_prefix("string ") {
        return format!("the string {v}");
    }
    match got {
        "map" => "an object".into(),
        "sequence" => "a list".into(),
        "unit value" | "null" | "Option value" => "null".into(),
        _ => got.to_owned(),
    }
}

/// A value that did not parse as `type_name` (a path or query parameter), in words.
pub fn parse_message(field: &str, value: &str, type_name: &str) -> String {
    let want = type_words(type_name).unwrap_or("another form");
    format!("{field} must be {want}, got {value:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// serde's own messages for each form, from serde itself, in words with no Rust names.
    #[test]
    fn serde_refusals_are_told_in_words() {
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        #[serde(deny_unknown_fields)]
        struct Shape {
            n: Option<usize>,
            x: Option<f64>,
            i: Option<i64>,
            flag: Option<bool>,
            pair: Option<[f64; 2]>,
            list: Option<Vec<u32>>,
            inner: Option<Inner>,
            mode: Option<Mode>,
        }
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        struct Inner {
            k: u8,
        }
        #[derive(serde::Deserialize, Debug)]
        #[serde(rename_all = "snake_case")]
        enum Mode {
            Sample,
            Greedy,
        }
        let cases = [
            (r#"{"n": -5}"#, "n", "n must be a whole number ≥ 0, got -5"),
            (
                r#"{"n": "abc"}"#,
                "n",
                r#"n must be a whole number ≥ 0, got the string "abc""#,
            ),
            (
                r#"{"n": 1.5}"#,
                "n",
                "n must be a whole number ≥ 0, got 1.5",
            ),
            (
                r#"{"x": "1"}"#,
                "x",
                r#"x must be a number, got the string "1""#,
            ),
            (r#"{"i": true}"#, "i", "i must be a whole number, got true"),
            (
                r#"{"flag": 1}"#,
                "flag",
                "flag must be true or false, got 1",
            ),
            (
                r#"{"pair": [1]}"#,
                "pair",
                "pair must be a list of 2 values, got 1 values",
            ),
            (
                r#"{"list": {}}"#,
                "list",
                "list must be a list, got an object",
            ),
            (r#"{"inner": 3}"#, "inner", "inner must be an object, got 3"),
            (r#"{"inner": {}}"#, "inner", "`k` is required"),
            (
                r#"{"mode": "fast"}"#,
                "mode",
                "mode must be `sample` or `greedy`, got `fast`",
            ),
            (
                r#"{"nope": 1}"#,
                "nope",
                "`nope` is not a field here: it takes one of `n`, `x`, `i`, `flag`, `pair`, `list`, `inner`, `mode`",
            ),
        ];
        for (body, path, words) in cases {
            let e = serde_path_to_error::deserialize::<_, Shape>(
                &mut serde_json::Deserializer::from_str(body),
            )
            .unwrap_err();
            assert_eq!(e.path().to_string(), path, "{body}");
            let told = serde_message(path, &e.into_inner().to_string());
            assert_eq!(told, words, "{body}");
            for rust in [
                "usize", "i64", "f64", "Some(", "enum", "variant", "sequence", "map",
            ] {
                assert!(!told.contains(rust), "{body}: {told}");
            }
        }
    }

    /// Job specs are read from a parsed value, whose enums say what they take differently.
    #[test]
    fn a_parsed_value_is_refused_in_words_too() {
        #[derive(serde::Deserialize, Debug)]
        #[serde(rename_all = "snake_case")]
        enum Mode {
            Sample,
        }
        let e = serde_path_to_error::deserialize::<_, Mode>(serde_json::json!(2)).unwrap_err();
        let told = serde_message("mode", &e.into_inner().to_string());
        assert_eq!(told, "mode must be a string or an object, got 2");
    }

    #[test]
    fn unparsed_parameters_name_the_form() {
        assert_eq!(
            parse_message("id", "abc", "i64"),
            r#"id must be a whole number, got "abc""#
        );
        assert_eq!(
            parse_message("limit", "-1", "u32"),
            r#"limit must be a whole number ≥ 0, got "-1""#
        );
    }
}
