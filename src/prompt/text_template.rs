//! Prompt text from a Jinja template (minijinja) with a declared set of variables: a template that
//! names any other variable — or attribute of one, in any branch — is refused when it loads, and
//! rendering runs under [`UndefinedBehavior::Strict`], so a missing value is an error instead of an
//! empty string in the prompt.
//!
//! Filters for numbers, so templates print them the way the plan format does (COT_FORMAT.md):
//! `fixed(n)` — `n` decimals; `signed(n)` — `n` decimals with an explicit sign (`+0.00`, never
//! `-0.00`).

use std::collections::BTreeSet;

use minijinja::{AutoEscape, Environment, UndefinedBehavior};
use serde::Serialize;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TextTemplateError {
    #[error("prompt template {name}: {message}")]
    Syntax { name: String, message: String },
    #[error(
        "prompt template {name} uses {variables:?}, which are not among its variables {declared:?}"
    )]
    UnknownVariables {
        name: String,
        variables: Vec<String>,
        declared: Vec<String>,
    },
    #[error("prompt template {name}: rendering failed: {message}")]
    Render { name: String, message: String },
}

/// A compiled template and the variables (and `variable.attribute`s) it may use.
#[derive(Debug)]
pub struct TextTemplate {
    env: Environment<'static>,
    name: String,
}

impl TextTemplate {
    /// Compiles `source`; `variables` lists the top-level names and the `name.attribute` lookups the
    /// template may make.
    pub fn new(name: &str, source: &str, variables: &[&str]) -> Result<Self, TextTemplateError> {
        let mut env = Environment::new();
        env.set_undefined_behavior(UndefinedBehavior::Strict);
        // Plain text: nothing is HTML-escaped whatever the file is called.
        env.set_auto_escape_callback(|_| AutoEscape::None);
        // A prompt file ends in a newline that is not part of the prompt (as `trim_end` did).
        env.set_keep_trailing_newline(false);
        env.add_filter("fixed", |v: f64, decimals: usize| fixed(v, decimals, false));
        env.add_filter("signed", |v: f64, decimals: usize| fixed(v, decimals, true));
        env.add_template_owned(name.to_string(), source.to_string())
            .map_err(|e| TextTemplateError::Syntax {
                name: name.into(),
                message: describe(&e),
            })?;
        let template = env
            .get_template(name)
            .map_err(|e| TextTemplateError::Syntax {
                name: name.into(),
                message: describe(&e),
            })?;
        let declared: BTreeSet<&str> = variables.iter().copied().collect();
        let unknown: Vec<String> = template
            .undeclared_variables(true)
            .into_iter()
            .filter(|v| !declared.contains(v.as_str()))
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        if !unknown.is_empty() {
            return Err(TextTemplateError::UnknownVariables {
                name: name.into(),
                variables: unknown,
                declared: declared.iter().map(|s| s.to_string()).collect(),
            });
        }
        Ok(Self {
            env,
            name: name.into(),
        })
    }

    /// Renders with `context` (a struct or map whose fields are the variables).
    pub fn render(&self, context: &impl Serialize) -> Result<String, TextTemplateError> {
        let render_error = |e: minijinja::Error| TextTemplateError::Render {
            name: self.name.clone(),
            message: describe(&e),
        };
        self.env
            .get_template(&self.name)
            .and_then(|t| t.render(context))
            .map_err(render_error)
    }
}

/// minijinja's error with its line, for a message that points into the template file.
fn describe(e: &minijinja::Error) -> String {
    match e.line() {
        Some(line) => format!("line {line}: {e}"),
        None => e.to_string(),
    }
}

fn fixed(v: f64, decimals: usize, signed: bool) -> String {
    let decimals = decimals.min(9);
    let mut text = format!("{v:.decimals$}");
    // `format!` keeps the sign of a negative value that rounds to zero ("-0.00").
    if text.starts_with('-') && text[1..].chars().all(|c| c == '0' || c == '.') {
        text.remove(0);
    }
    if signed && !text.starts_with('-') {
        text.insert(0, '+');
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn renders_declared_variables_and_number_filters() {
        let t = TextTemplate::new(
            "t",
            "{{ a.v | signed(2) }} {{ a.v | fixed(1) }} {{ b | signed(0) }} {{ c }}\n",
            &["a", "a.v", "b", "c"],
        )
        .expect("compiles");
        let out = t
            .render(&json!({"a": {"v": -0.004}, "b": 3.0, "c": "x"}))
            .expect("renders");
        assert_eq!(out, "+0.00 0.0 +3 x");
    }

    #[test]
    fn unknown_variables_are_refused_at_load_even_in_untaken_branches() {
        let e = TextTemplate::new("t", "{% if false %}{{ typo }}{% endif %}{{ a }}", &["a"])
            .expect_err("typo is not declared");
        assert!(
            matches!(&e, TextTemplateError::UnknownVariables { variables, .. } if variables == &["typo"]),
            "{e}"
        );
        let e = TextTemplate::new("t", "{{ a.nope }}", &["a", "a.v"]).expect_err("attribute");
        assert!(e.to_string().contains("a.nope"), "{e}");
    }

    #[test]
    fn a_missing_value_is_an_error_not_an_empty_string() {
        let t = TextTemplate::new("t", "[{{ a.v }}]", &["a", "a.v"]).expect("compiles");
        let e = t.render(&json!({"a": {}})).expect_err("strict");
        assert!(matches!(e, TextTemplateError::Render { .. }), "{e}");
    }

    #[test]
    fn syntax_errors_name_the_line() {
        let e = TextTemplate::new("t", "ok\n{% if %}", &[]).expect_err("syntax");
        assert!(e.to_string().contains("line 2"), "{e}");
    }
}
