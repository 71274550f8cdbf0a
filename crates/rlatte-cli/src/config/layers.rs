//! Partial RON overlays that keep track of where every value came from.
//!
//! `ron::Value` drops enum variant names and every source position, so this
//! module keeps its own small tree: a RON struct (`Name(field: value, ...)` or
//! `(field: value, ...)`) is a [`Node::Struct`] whose fields merge recursively;
//! anything else (numbers, strings, enum variants, lists, tuples, options) is
//! a [`Node::Leaf`] of tokens that an overlay replaces as a whole. Every token
//! remembers its [`Origin`] (file, line, column). After merging, [`Layers::emit`]
//! writes the tree back as RON text plus a position map, so an error that `ron`
//! reports in the merged text is traced back to the file, line and column that
//! wrote the offending value.

use std::fmt;
use std::sync::Arc;

/// Where a token was written: a file (or a command-line flag), 1-based line and column.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Origin {
    /// File path or a description such as `command line (--seed)`.
    pub file: Arc<str>,
    /// 1-based line.
    pub line: usize,
    /// 1-based column (in characters).
    pub col: usize,
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}:{}", self.file, self.line, self.col)
    }
}

/// An error located in one of the layered files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LocatedError {
    /// Where the problem is.
    pub origin: Origin,
    /// What is wrong and what to do.
    pub message: String,
}

impl fmt::Display for LocatedError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.origin, self.message)
    }
}

impl std::error::Error for LocatedError {}

/// Largest config file read: configs take kilobytes; anything larger is
/// refused before it is read.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// The text of the config file at `path`, or an error located at its start
/// (missing, unreadable, not UTF-8, or larger than [`MAX_CONFIG_BYTES`]).
pub fn read_config_file(path: &std::path::Path) -> Result<String, LocatedError> {
    let err = |message: String| LocatedError {
        origin: Origin {
            file: path.display().to_string().into(),
            line: 1,
            col: 1,
        },
        message,
    };
    let meta =
        std::fs::metadata(path).map_err(|e| err(format!("cannot read the config file: {e}")))?;
    if !meta.is_file() {
        return Err(err("not a config file (not a regular file)".into()));
    }
    if meta.len() > MAX_CONFIG_BYTES {
        return Err(err(format!(
            "{} bytes: not a config file (at most {MAX_CONFIG_BYTES} bytes)",
            meta.len()
        )));
    }
    crate::text_file::read_text(path, MAX_CONFIG_BYTES)
        .map_err(|e| err(format!("cannot read the config file: {:#}", e.root_cause())))
}

#[derive(Debug, Clone, PartialEq)]
struct Token {
    text: String,
    origin: Origin,
    /// Whitespace or a comment stood before this token in its source.
    space_before: bool,
}

/// One node of a layered RON document.
#[derive(Debug, Clone, PartialEq)]
enum Node {
    Struct(StructNode),
    Leaf(Vec<Token>),
}

#[derive(Debug, Clone, PartialEq)]
struct StructNode {
    name: Option<Token>,
    /// `Name((fields))`: a newtype enum variant or struct around a struct.
    newtype: bool,
    open: Origin,
    fields: Vec<(Token, Node)>,
}

/// A RON document built by overlaying files; see the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct Layers {
    root: Node,
    extensions: Vec<String>,
}

/// The merged document as RON text, with a map from text positions to origins.
#[derive(Debug, Clone)]
pub struct Emitted {
    /// RON text of the merged document.
    pub text: String,
    /// `(line, col, origin, dotted field path)` of every emitted token, in text order (1-based).
    spans: Vec<(usize, usize, Origin, String)>,
}

impl Emitted {
    /// The origin of the token at or before a 1-based position of [`Emitted::text`].
    pub fn origin_at(&self, line: usize, col: usize) -> Option<(&Origin, &str)> {
        let mut best = None;
        for (l, c, o, p) in &self.spans {
            if (*l, *c) <= (line, col) {
                best = Some((o, p.as_str()));
            } else {
                break;
            }
        }
        best.or_else(|| self.spans.first().map(|s| (&s.2, s.3.as_str())))
    }
}

fn is_ident_start(c: char) -> bool {
    c.is_ascii_alphabetic() || c == '_'
}

fn is_ident_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_'
}

fn tokenize(src: &str, file: &Arc<str>) -> Result<Vec<Token>, LocatedError> {
    let chars: Vec<char> = src.chars().collect();
    let mut tokens = Vec::new();
    let (mut i, mut line, mut col) = (0usize, 1usize, 1usize);
    let mut space = false;
    let err = |line, col, message: &str| LocatedError {
        origin: Origin {
            file: file.clone(),
            line,
            col,
        },
        message: message.to_string(),
    };
    // Advance over chars[i..j], updating line and column.
    fn advance(chars: &[char], i: &mut usize, j: usize, line: &mut usize, col: &mut usize) {
        while *i < j {
            if chars[*i] == '\n' {
                *line += 1;
                *col = 1;
            } else {
                *col += 1;
            }
            *i += 1;
        }
    }
    while i < chars.len() {
        let c = chars[i];
        if c.is_whitespace() {
            let next = i + 1;
            advance(&chars, &mut i, next, &mut line, &mut col);
            space = true;
            continue;
        }
        if c == '/' && chars.get(i + 1) == Some(&'/') {
            let mut j = i;
            while j < chars.len() && chars[j] != '\n' {
                j += 1;
            }
            advance(&chars, &mut i, j, &mut line, &mut col);
            space = true;
            continue;
        }
        if c == '/' && chars.get(i + 1) == Some(&'*') {
            let (l0, c0) = (line, col);
            let mut depth = 0usize;
            let mut j = i;
            loop {
                if j + 1 >= chars.len() {
                    return Err(err(l0, c0, "unterminated block comment"));
                }
                if chars[j] == '/' && chars[j + 1] == '*' {
                    depth += 1;
                    j += 2;
                } else if chars[j] == '*' && chars[j + 1] == '/' {
                    depth -= 1;
                    j += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    j += 1;
                }
            }
            advance(&chars, &mut i, j, &mut line, &mut col);
            space = true;
            continue;
        }
        let start = i;
        let (l0, c0) = (line, col);
        let mut j = i + 1;
        if c == '"' {
            while j < chars.len() && chars[j] != '"' {
                if chars[j] == '\\' {
                    j += 1;
                }
                j += 1;
            }
            if j >= chars.len() {
                return Err(err(l0, c0, "unterminated string"));
            }
            j += 1;
        } else if c == 'r' && matches!(chars.get(i + 1), Some('"') | Some('#')) {
            let mut hashes = 0;
            while chars.get(j) == Some(&'#') {
                hashes += 1;
                j += 1;
            }
            if chars.get(j) != Some(&'"') {
                return Err(err(l0, c0, "malformed raw string"));
            }
            j += 1;
            loop {
                if j >= chars.len() {
                    return Err(err(l0, c0, "unterminated raw string"));
                }
                if chars[j] == '"' && (0..hashes).all(|h| chars.get(j + 1 + h) == Some(&'#')) {
                    j += 1 + hashes;
                    break;
                }
                j += 1;
            }
        } else if c == '\'' {
            while j < chars.len() && chars[j] != '\'' {
                if chars[j] == '\\' {
                    j += 1;
                }
                j += 1;
            }
            if j >= chars.len() {
                return Err(err(l0, c0, "unterminated character"));
            }
            j += 1;
        } else if is_ident_start(c) || c.is_ascii_digit() || c == '.' {
            // identifiers, keywords and numbers (including 1e-3, 0x1F, 1_000)
            while j < chars.len()
                && (is_ident_char(chars[j])
                    || chars[j] == '.'
                    || ((chars[j] == '-' || chars[j] == '+')
                        && matches!(chars[j - 1], 'e' | 'E')
                        && (c.is_ascii_digit() || c == '.')))
            {
                j += 1;
            }
        } else if (c == '-' || c == '+')
            && chars
                .get(i + 1)
                .is_some_and(|d| d.is_ascii_digit() || *d == '.' || *d == 'i')
        {
            while j < chars.len()
                && (is_ident_char(chars[j])
                    || chars[j] == '.'
                    || ((chars[j] == '-' || chars[j] == '+') && matches!(chars[j - 1], 'e' | 'E')))
            {
                j += 1;
            }
        } else if "()[]{},:#!".contains(c) {
            // single-character punctuation
        } else {
            return Err(err(l0, c0, &format!("unexpected character `{c}`")));
        }
        let text: String = chars[start..j].iter().collect();
        advance(&chars, &mut i, j, &mut line, &mut col);
        tokens.push(Token {
            text,
            origin: Origin {
                file: file.clone(),
                line: l0,
                col: c0,
            },
            space_before: space,
        });
        space = false;
    }
    Ok(tokens)
}

fn is_ident(t: &Token) -> bool {
    t.text.chars().next().is_some_and(is_ident_start) && t.text.chars().all(is_ident_char)
}

struct Parser {
    tokens: Vec<Token>,
    pos: usize,
    file: Arc<str>,
    end: Origin,
}

impl Parser {
    fn peek(&self, k: usize) -> Option<&Token> {
        self.tokens.get(self.pos + k)
    }

    fn is(&self, k: usize, text: &str) -> bool {
        self.peek(k).is_some_and(|t| t.text == text)
    }

    fn error_here(&self, message: &str) -> LocatedError {
        LocatedError {
            origin: self
                .peek(0)
                .map(|t| t.origin.clone())
                .unwrap_or_else(|| self.end.clone()),
            message: message.to_string(),
        }
    }

    fn value(&mut self) -> Result<Node, LocatedError> {
        let named = self.peek(0).is_some_and(is_ident)
            && self.is(1, "(")
            && self.peek(2).is_some_and(is_ident)
            && self.is(3, ":");
        let newtype = self.peek(0).is_some_and(is_ident)
            && self.is(1, "(")
            && self.is(2, "(")
            && self.peek(3).is_some_and(is_ident)
            && self.is(4, ":");
        let anonymous = self.is(0, "(") && self.peek(1).is_some_and(is_ident) && self.is(2, ":");
        if named || anonymous || newtype {
            let name = if named || newtype {
                let t = self.tokens[self.pos].clone();
                self.pos += 1;
                Some(t)
            } else {
                None
            };
            if newtype {
                self.pos += 1;
            }
            let open = self.tokens[self.pos].origin.clone();
            self.pos += 1;
            let mut fields: Vec<(Token, Node)> = Vec::new();
            // field name -> line first set (a set: no quadratic scan of `fields`)
            let mut seen: std::collections::HashMap<String, usize> = Default::default();
            loop {
                if self.is(0, ")") {
                    self.pos += 1;
                    break;
                }
                let key = match self.peek(0) {
                    Some(t) if is_ident(t) => t.clone(),
                    _ => return Err(self.error_here("expected a field name or `)`")),
                };
                self.pos += 1;
                if !self.is(0, ":") {
                    return Err(self.error_here("expected `:` after the field name"));
                }
                self.pos += 1;
                let value = self.value()?;
                if let Some(first) = seen.insert(key.text.clone(), key.origin.line) {
                    return Err(LocatedError {
                        origin: key.origin.clone(),
                        message: format!(
                            "field `{}` is set twice (first at line {first}); remove one",
                            key.text
                        ),
                    });
                }
                fields.push((key, value));
                if self.is(0, ",") {
                    self.pos += 1;
                } else if !self.is(0, ")") {
                    return Err(self.error_here("expected `,` or `)` after the value"));
                }
            }
            if newtype {
                if !self.is(0, ")") {
                    return Err(self.error_here("expected `)` closing the newtype"));
                }
                self.pos += 1;
            }
            return Ok(Node::Struct(StructNode {
                name,
                newtype,
                open,
                fields,
            }));
        }
        // A leaf: everything up to a `,` or an unmatched closer at depth 0.
        let start = self.pos;
        let mut depth = 0i32;
        while let Some(t) = self.peek(0) {
            match t.text.as_str() {
                "(" | "[" | "{" => depth += 1,
                ")" | "]" | "}" => {
                    if depth == 0 {
                        break;
                    }
                    depth -= 1;
                }
                "," if depth == 0 => break,
                _ => {}
            }
            self.pos += 1;
        }
        if depth != 0 {
            return Err(LocatedError {
                origin: self.tokens[start].origin.clone(),
                message: "unbalanced brackets in this value".into(),
            });
        }
        if self.pos == start {
            return Err(self.error_here("expected a value"));
        }
        Ok(Node::Leaf(self.tokens[start..self.pos].to_vec()))
    }
}

impl Layers {
    /// Parse one RON document. `file` names it in error messages.
    pub fn parse(src: &str, file: &str) -> Result<Self, LocatedError> {
        let file: Arc<str> = Arc::from(file);
        // Let ron report plain syntax errors itself: its messages are better.
        if let Err(e) = ron::from_str::<ron::Value>(src) {
            return Err(LocatedError {
                origin: Origin {
                    file: file.clone(),
                    line: e.position.line,
                    col: e.position.col,
                },
                message: e.code.to_string(),
            });
        }
        let mut tokens = tokenize(src, &file)?;
        let mut extensions = Vec::new();
        while tokens.len() >= 3 && tokens[0].text == "#" && tokens[1].text == "!" {
            let close = tokens
                .iter()
                .position(|t| t.text == "]")
                .unwrap_or(tokens.len() - 1);
            extensions.push(
                tokens[..=close]
                    .iter()
                    .map(|t| t.text.as_str())
                    .collect::<String>(),
            );
            tokens.drain(..=close);
        }
        let lines = src.lines().count().max(1);
        let end = Origin {
            file: file.clone(),
            line: lines,
            col: src.lines().last().map_or(1, |l| l.chars().count() + 1),
        };
        let mut parser = Parser {
            tokens,
            pos: 0,
            file: file.clone(),
            end,
        };
        let root = parser.value()?;
        if parser.pos != parser.tokens.len() {
            return Err(parser.error_here("unexpected text after the document"));
        }
        let _ = &parser.file;
        Ok(Layers { root, extensions })
    }

    /// Parse a one-value overlay for a dotted path, e.g. (`train.seed`, `3`), as written by a flag.
    pub fn from_flag(path: &str, value_ron: &str, flag: &str) -> Result<Self, LocatedError> {
        let mut doc = String::new();
        let parts: Vec<&str> = path.split('.').collect();
        for p in &parts {
            doc.push('(');
            doc.push_str(p);
            doc.push(':');
        }
        doc.push_str(value_ron);
        for _ in &parts {
            doc.push(')');
        }
        Self::parse(&doc, &format!("command line ({flag})"))
    }

    /// Overlay `other` on `self`: structs merge field by field, anything else is replaced.
    pub fn overlay(&mut self, other: Layers) {
        for e in other.extensions {
            if !self.extensions.contains(&e) {
                self.extensions.push(e);
            }
        }
        merge(&mut self.root, other.root);
    }

    /// The origin of the value at a dotted field path (e.g. `sac.batch_size`):
    /// where its deepest written part was set (`sac.critic_optimizer` when
    /// the check names `sac.critic_optimizer.lr` and the file set the whole
    /// struct), if any part is.
    pub fn origin_of(&self, path: &str) -> Option<Origin> {
        let mut node = &self.root;
        let mut origin = None;
        for part in path.split('.') {
            let Node::Struct(s) = node else { break };
            // the deepest field that is written is where the value comes from
            let Some((k, v)) = s.fields.iter().find(|(k, _)| k.text == part) else {
                break;
            };
            origin = Some(k.origin.clone());
            node = v;
        }
        origin
    }

    /// The leaf text at a dotted path (e.g. `env.task` → `CartpoleSwingup`), if it is a leaf.
    pub fn leaf_text(&self, path: &str) -> Option<String> {
        let mut node = &self.root;
        for part in path.split('.') {
            let Node::Struct(s) = node else { return None };
            node = &s.fields.iter().find(|(k, _)| k.text == part)?.1;
        }
        match node {
            Node::Leaf(toks) => Some(join(toks)),
            Node::Struct(_) => None,
        }
    }

    /// The variant or struct name at a dotted path: `RLatte` for
    /// `RLatte((..))`, `State` for the leaf `State`; `None` when unnamed or unset.
    pub fn name_at(&self, path: &str) -> Option<String> {
        let mut node = &self.root;
        for part in path.split('.') {
            let Node::Struct(s) = node else { return None };
            node = &s.fields.iter().find(|(k, _)| k.text == part)?.1;
        }
        match node {
            Node::Struct(s) => s.name.as_ref().map(|t| t.text.clone()),
            Node::Leaf(toks) => toks.first().filter(|t| is_ident(t)).map(|t| t.text.clone()),
        }
    }

    /// The merged document as RON text with its position map.
    pub fn emit(&self) -> Emitted {
        let mut out = Emitter {
            text: String::new(),
            spans: Vec::new(),
            line: 1,
            col: 1,
            path: Vec::new(),
        };
        for e in &self.extensions {
            out.raw(e);
            out.newline();
        }
        out.node(&self.root, 0);
        out.newline();
        Emitted {
            text: out.text,
            spans: out.spans,
        }
    }

    /// Deserialise the merged document, tracing any error back to its origin.
    pub fn deserialize<T: serde::de::DeserializeOwned>(&self) -> Result<T, LocatedError> {
        let emitted = self.emit();
        ron::from_str::<T>(&emitted.text).map_err(|e| {
            let (origin, path) = emitted
                .origin_at(e.position.line, e.position.col)
                .map(|(o, p)| (o.clone(), p.to_string()))
                .unwrap_or((
                    Origin {
                        file: Arc::from("<merged configuration>"),
                        line: e.position.line,
                        col: e.position.col,
                    },
                    String::new(),
                ));
            let message = if path.is_empty() {
                e.code.to_string()
            } else {
                format!("`{path}`: {}", e.code)
            };
            LocatedError { origin, message }
        })
    }
}

fn join(toks: &[Token]) -> String {
    let mut s = String::new();
    for (i, t) in toks.iter().enumerate() {
        if i > 0 && t.space_before {
            s.push(' ');
        }
        s.push_str(&t.text);
    }
    s
}

fn merge(base: &mut Node, over: Node) {
    match (base, over) {
        (Node::Struct(b), Node::Struct(o)) => {
            let same_name = match (&b.name, &o.name) {
                (Some(x), Some(y)) => x.text == y.text,
                _ => true,
            };
            if !same_name {
                *b = o;
                return;
            }
            if o.name.is_some() {
                // the overlay names the struct: errors about it are the overlay's
                b.name = o.name;
                b.newtype = o.newtype;
                b.open = o.open;
            }
            for (k, v) in o.fields {
                if let Some((bk, bv)) = b.fields.iter_mut().find(|(bk, _)| bk.text == k.text) {
                    *bk = k;
                    merge(bv, v);
                } else {
                    b.fields.push((k, v));
                }
            }
        }
        (b, o) => *b = o,
    }
}

struct Emitter {
    text: String,
    spans: Vec<(usize, usize, Origin, String)>,
    line: usize,
    col: usize,
    path: Vec<String>,
}

impl Emitter {
    fn raw(&mut self, s: &str) {
        self.text.push_str(s);
        self.col += s.chars().count();
    }

    fn newline(&mut self) {
        self.text.push('\n');
        self.line += 1;
        self.col = 1;
    }

    fn token(&mut self, t: &Token, space: bool) {
        if space {
            self.raw(" ");
        }
        self.spans
            .push((self.line, self.col, t.origin.clone(), self.path.join(".")));
        self.raw(&t.text);
    }

    fn node(&mut self, node: &Node, indent: usize) {
        match node {
            Node::Leaf(toks) => {
                for (i, t) in toks.iter().enumerate() {
                    self.token(t, i > 0 && t.space_before);
                }
            }
            Node::Struct(s) => {
                if let Some(n) = &s.name {
                    self.token(n, false);
                }
                self.spans
                    .push((self.line, self.col, s.open.clone(), self.path.join(".")));
                self.raw(if s.newtype { "((" } else { "(" });
                self.newline();
                for (k, v) in &s.fields {
                    self.raw(&"    ".repeat(indent + 1));
                    self.path.push(k.text.clone());
                    self.token(k, false);
                    self.raw(": ");
                    self.node(v, indent + 1);
                    self.path.pop();
                    self.raw(",");
                    self.newline();
                }
                self.raw(&"    ".repeat(indent));
                self.raw(if s.newtype { "))" } else { ")" });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        a: u32,
        kind: Kind,
        list: Vec<f32>,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    enum Kind {
        One,
        Two,
        Shift { pad: u32 },
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        inner: Inner,
        name: String,
        opt: Option<u8>,
    }

    const BASE: &str = "// base\nOuter(\n    inner: (a: 1, kind: One, list: [1.0, -2e-3]),\n    name: \"x, (y)\",\n    opt: None,\n)\n";

    #[test]
    fn overlay_merges_nested_fields_and_keeps_enum_names() {
        let mut l = Layers::parse(BASE, "base.ron").unwrap();
        l.overlay(Layers::parse("(inner: (kind: Two))", "over.ron").unwrap());
        l.overlay(Layers::from_flag("opt", "Some(3)", "--opt").unwrap());
        let v: Outer = l.deserialize().unwrap();
        assert_eq!(
            v,
            Outer {
                inner: Inner {
                    a: 1,
                    kind: Kind::Two,
                    list: vec![1.0, -2e-3]
                },
                name: "x, (y)".into(),
                opt: Some(3)
            }
        );
        assert_eq!(
            l.origin_of("inner.kind").unwrap().to_string(),
            "over.ron:1:10"
        );
        assert_eq!(l.leaf_text("inner.kind").as_deref(), Some("Two"));
    }

    #[test]
    fn struct_variants_merge_or_replace() {
        let mut l = Layers::parse(
            "(inner: (a: 1, kind: Shift(pad: 4), list: []), name: \"\", opt: None)",
            "b",
        )
        .unwrap();
        l.overlay(Layers::parse("(inner: (kind: (pad: 8)))", "o").unwrap());
        let v: Outer = l.deserialize().unwrap();
        assert_eq!(v.inner.kind, Kind::Shift { pad: 8 });
    }

    #[derive(Debug, Deserialize, PartialEq)]
    enum Obs {
        Pixels(Px),
        State,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Px {
        size: u32,
        kind: Kind,
    }

    #[test]
    fn newtype_variants_merge_field_by_field() {
        let mut l = Layers::parse("Pixels((size: 3, kind: One))", "b").unwrap();
        l.overlay(Layers::parse("(kind: Two)", "o").unwrap());
        assert_eq!(
            l.deserialize::<Obs>().unwrap(),
            Obs::Pixels(Px {
                size: 3,
                kind: Kind::Two
            })
        );
        l.overlay(Layers::parse("State", "o2").unwrap());
        assert_eq!(l.deserialize::<Obs>().unwrap(), Obs::State);
        l.overlay(Layers::parse("Pixels((size: 5, kind: One))", "o3").unwrap());
        assert_eq!(
            l.deserialize::<Obs>().unwrap(),
            Obs::Pixels(Px {
                size: 5,
                kind: Kind::One
            })
        );
    }

    #[test]
    fn unknown_field_points_at_the_overlay_file() {
        let mut l = Layers::parse(BASE, "base.ron").unwrap();
        l.overlay(Layers::parse("(\n  inner: (\n    bogus: 3,\n  ),\n)", "over.ron").unwrap());
        let e = l.deserialize::<Outer>().unwrap_err();
        assert_eq!(
            (e.origin.file.as_ref(), e.origin.line, e.origin.col),
            ("over.ron", 3, 5),
            "{e}"
        );
        assert!(e.message.contains("bogus"), "{e}");
    }

    #[test]
    fn wrong_type_points_at_the_value() {
        let mut l = Layers::parse(BASE, "base.ron").unwrap();
        l.overlay(Layers::parse("(inner: (a: \"three\"))", "over.ron").unwrap());
        let e = l.deserialize::<Outer>().unwrap_err();
        assert_eq!(
            (e.origin.file.as_ref(), e.origin.line),
            ("over.ron", 1),
            "{e}"
        );
        assert_eq!(e.origin.col, 13, "{e}");
        assert!(e.message.starts_with("`inner.a`"), "{e}");
    }

    #[test]
    fn syntax_errors_carry_ron_positions() {
        let e = Layers::parse("(a: 1,\n b: [1, 2)", "bad.ron").unwrap_err();
        assert_eq!(e.origin.file.as_ref(), "bad.ron");
        assert_eq!(e.origin.line, 2, "{e}");
    }

    #[test]
    fn duplicate_fields_are_rejected() {
        let e = Layers::parse("(a: 1,\n a: 2)", "d.ron").unwrap_err();
        assert_eq!((e.origin.line, e.origin.col), (2, 2), "{e}");
    }
}
