//! A pickle reader that never executes anything.
//!
//! It interprets the pickle opcodes of protocols 0–5 as a stack machine that builds a
//! tree of [`Value`]s. Calls (`REDUCE`, `NEWOBJ`, `BUILD`) are recorded, not performed;
//! every `GLOBAL`/`STACK_GLOBAL` must be on the caller's allow-list, or reading stops with
//! [`FormatError::ForbiddenGlobal`] naming it. Interpretation of the tree (numpy arrays,
//! chumpy objects, scipy matrices) happens afterwards, in plain Rust.
//!
//! Limits: lengths are checked against the remaining input before anything is allocated;
//! nesting deeper than [`MAX_DEPTH`] and memo indices beyond the input size are errors.

use std::collections::HashMap;

use crate::error::{FormatError, Result};

/// Deepest nesting of containers accepted.
pub const MAX_DEPTH: usize = 512;

/// A value built by the pickle machine.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `True`/`False`.
    Bool(bool),
    /// An integer that fits in i64.
    Int(i64),
    /// A larger integer: little-endian two's-complement bytes.
    BigInt(Vec<u8>),
    /// A float.
    Float(f64),
    /// Bytes (Python 3 `bytes`, Python 2 `str`).
    Bytes(Vec<u8>),
    /// Text (Python 3 `str`, Python 2 `unicode`).
    Str(String),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A list.
    List(Vec<Value>),
    /// A dict, in insertion order. A key set twice appears twice and the later entry is
    /// the value (Python's semantics, which [`Value::get`] and [`Value::keys`] follow);
    /// de-duplicating on insertion would make reading quadratic in the number of keys.
    Dict(Vec<(Value, Value)>),
    /// A set or frozenset.
    Set(Vec<Value>),
    /// A reference to an allowed global (`module.name`).
    Global {
        /// Module.
        module: String,
        /// Name.
        name: String,
    },
    /// `func(*args)`, not performed.
    Reduce {
        /// The callable.
        func: Box<Value>,
        /// Its argument tuple.
        args: Box<Value>,
    },
    /// `cls.__new__(cls, *args)`, not performed.
    Object {
        /// The class.
        class: Box<Value>,
        /// Its argument tuple.
        args: Box<Value>,
    },
    /// `obj.__setstate__(state)`, not performed.
    Build {
        /// The object.
        obj: Box<Value>,
        /// Its state.
        state: Box<Value>,
    },
}

impl Value {
    /// Text of a `Str`, or of `Bytes` decoded as latin-1 (Python 2 strings).
    pub fn as_text(&self) -> Option<String> {
        match self {
            Value::Str(s) => Some(s.clone()),
            Value::Bytes(b) => Some(b.iter().map(|c| *c as char).collect()),
            _ => None,
        }
    }

    /// The integer value of an `Int` or `Bool`.
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// Items of a tuple or list.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// `(module, name)` when this is a global.
    pub fn as_global(&self) -> Option<(&str, &str)> {
        match self {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// Looks up a text key in a dict (keys may be `Str` or Python-2 `Bytes`).
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items
                .iter()
                .rfind(|(k, _)| k.as_text().as_deref() == Some(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// Dict keys as text, each once, in order of first insertion.
    pub fn keys(&self) -> Vec<String> {
        match self {
            Value::Dict(items) => {
                let mut seen = std::collections::HashSet::new();
                items
                    .iter()
                    .filter_map(|(k, _)| k.as_text())
                    .filter(|k| seen.insert(k.clone()))
                    .collect()
            }
            _ => vec![],
        }
    }

    /// A short description for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::BigInt(_) => "int",
            Value::Float(_) => "float",
            Value::Bytes(_) => "bytes",
            Value::Str(_) => "str",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Set(_) => "set",
            Value::Global { .. } => "global",
            Value::Reduce { .. } => "call",
            Value::Object { .. } => "object",
            Value::Build { .. } => "built object",
        }
    }
}

/// Globals a pickle may name. Entries are `("module", "name")`; a name of `"*"` allows
/// every name in that module.
#[derive(Debug, Clone, Default)]
pub struct AllowList {
    entries: Vec<(String, String)>,
}

impl AllowList {
    /// An allow-list from `(module, name)` pairs.
    pub fn new<'a>(entries: impl IntoIterator<Item = (&'a str, &'a str)>) -> AllowList {
        AllowList {
            entries: entries
                .into_iter()
                .map(|(m, n)| (m.to_string(), n.to_string()))
                .collect(),
        }
    }

    /// What numpy arrays, dtypes and scalars need, in every numpy and Python version
    /// (plus `set` and `_codecs.encode`, which Python 3 uses for Python-2-compatible bytes).
    pub fn numpy() -> AllowList {
        AllowList::new([
            ("numpy.core.multiarray", "_reconstruct"),
            ("numpy._core.multiarray", "_reconstruct"),
            ("numpy.core.multiarray", "scalar"),
            ("numpy._core.multiarray", "scalar"),
            ("numpy.core.numeric", "_frombuffer"),
            ("numpy._core.numeric", "_frombuffer"),
            ("numpy", "ndarray"),
            ("numpy", "dtype"),
            ("__builtin__", "set"),
            ("builtins", "set"),
            ("__builtin__", "frozenset"),
            ("builtins", "frozenset"),
            ("_codecs", "encode"),
            ("collections", "OrderedDict"),
        ])
    }

    /// Adds entries.
    pub fn with<'a>(mut self, entries: impl IntoIterator<Item = (&'a str, &'a str)>) -> Self {
        self.entries.extend(
            entries
                .into_iter()
                .map(|(m, n)| (m.to_string(), n.to_string())),
        );
        self
    }

    fn allows(&self, module: &str, name: &str) -> bool {
        self.entries
            .iter()
            .any(|(m, n)| m == module && (n == name || n == "*"))
    }
}

const MARK_SENTINEL: usize = usize::MAX;

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<(Value, usize)>, // (value, nesting depth)
    marks: Vec<usize>,
    memo: HashMap<u32, (Value, usize)>,
    allow: &'a AllowList,
    /// Bytes that copying memo entries and `DUP` may still create: a few opcodes can
    /// otherwise copy a value exponentially often ("billion laughs").
    copy_budget: usize,
}

/// Approximate heap size of copying `v`, counting no further than `cap`.
fn copy_size(v: &Value, cap: usize) -> usize {
    let mut total = 0usize;
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        total += std::mem::size_of::<Value>();
        match v {
            Value::BigInt(b) | Value::Bytes(b) => total += b.len(),
            Value::Str(s) => total += s.len(),
            Value::Global { module, name } => total += module.len() + name.len(),
            Value::Tuple(items) | Value::List(items) | Value::Set(items) => todo.extend(items),
            Value::Dict(items) => {
                for (k, v) in items {
                    todo.push(k);
                    todo.push(v);
                }
            }
            Value::Reduce { func: a, args: b }
            | Value::Object { class: a, args: b }
            | Value::Build { obj: a, state: b } => {
                todo.push(a);
                todo.push(b);
            }
            Value::None | Value::Bool(_) | Value::Int(_) | Value::Float(_) => {}
        }
        if total > cap {
            break;
        }
    }
    total
}

/// Reads one pickle from `data`, refusing globals not in `allow`.
pub fn read_pickle(data: &[u8], allow: &AllowList) -> Result<Value> {
    let mut m = Machine {
        data,
        pos: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        allow,
        copy_budget: (64usize << 20).saturating_add(data.len().saturating_mul(16)),
    };
    m.run()
}

impl Machine<'_> {
    fn err(&self, msg: impl std::fmt::Display) -> FormatError {
        FormatError::malformed(format!("pickle, byte {}: {msg}", self.pos))
    }

    fn take(&mut self, n: usize) -> Result<&[u8]> {
        if n > self.data.len() - self.pos {
            return Err(self.err(format!(
                "needs {n} more bytes, only {} left (truncated?)",
                self.data.len() - self.pos
            )));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes(b.try_into().unwrap()))
    }

    fn u64(&mut self) -> Result<u64> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes(b.try_into().unwrap()))
    }

    fn line(&mut self) -> Result<String> {
        let rest = &self.data[self.pos..];
        let end = rest
            .iter()
            .position(|b| *b == b'\n')
            .ok_or_else(|| self.err("unterminated text argument"))?;
        let text: String = rest[..end].iter().map(|b| *b as char).collect();
        self.pos += end + 1;
        Ok(text)
    }

    fn sized(&mut self, n: u64) -> Result<Vec<u8>> {
        let n = usize::try_from(n).map_err(|_| self.err("length does not fit in memory"))?;
        Ok(self.take(n)?.to_vec())
    }

    fn push(&mut self, v: Value) {
        self.stack.push((v, 0));
    }

    fn push_nested(&mut self, v: Value, depth: usize) -> Result<()> {
        if depth > MAX_DEPTH {
            return Err(self.err(format!("nesting deeper than {MAX_DEPTH}")));
        }
        self.stack.push((v, depth));
        Ok(())
    }

    fn pop(&mut self) -> Result<(Value, usize)> {
        if self.marks.last().is_some_and(|m| *m == self.stack.len()) {
            return Err(self.err("stack underflow (pop across a mark)"));
        }
        self.stack.pop().ok_or_else(|| self.err("stack underflow"))
    }

    fn pop_mark(&mut self) -> Result<Vec<(Value, usize)>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err("no mark on the stack"))?;
        if m == MARK_SENTINEL || m > self.stack.len() {
            return Err(self.err("bad mark"));
        }
        Ok(self.stack.split_off(m))
    }

    fn top_mut(&mut self) -> Result<&mut (Value, usize)> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("stack underflow"));
        }
        Ok(self.stack.last_mut().unwrap())
    }

    fn global(&mut self, module: String, name: String) -> Result<()> {
        if !self.allow.allows(&module, &name) {
            return Err(FormatError::ForbiddenGlobal { module, name });
        }
        self.push(Value::Global { module, name });
        Ok(())
    }

    /// A copy of the top of the stack, charged to the copy budget before it is made.
    fn copy_of_top(&mut self) -> Result<(Value, usize)> {
        let cap = self.copy_budget;
        let size = copy_size(&self.top_mut()?.0, cap);
        self.charge_size(size)?;
        Ok(self.top_mut()?.clone())
    }

    fn memo_put(&mut self, idx: u32) -> Result<()> {
        let top = self.copy_of_top()?;
        self.memo.insert(idx, top);
        Ok(())
    }

    fn memo_get(&mut self, idx: u32) -> Result<()> {
        let (v, _) = self
            .memo
            .get(&idx)
            .ok_or_else(|| self.err(format!("memo entry {idx} was never stored")))?;
        let size = copy_size(v, self.copy_budget);
        self.charge_size(size)?;
        let (v, d) = self.memo[&idx].clone();
        self.push_nested(v, d)
    }

    /// Charges a copy of `size` bytes to the copy budget, before the copy is made.
    fn charge_size(&mut self, size: usize) -> Result<()> {
        self.copy_budget = self.copy_budget.checked_sub(size).ok_or_else(|| {
            self.err(
                "the pickle copies memoised values far beyond its own size (a decompression bomb?)",
            )
        })?;
        Ok(())
    }

    fn depth_of(items: &[(Value, usize)]) -> usize {
        items.iter().map(|(_, d)| *d).max().unwrap_or(0) + 1
    }

    fn run(&mut self) -> Result<Value> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(self.err(format!("unsupported pickle protocol {proto}")));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint only
                }
                b'.' => {
                    let (v, _) = self.pop()?;
                    return Ok(v);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let top = self.copy_of_top()?;
                    self.stack.push(top);
                }
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'I' => {
                    let l = self.line()?;
                    let v = match l.as_str() {
                        "01" => Value::Bool(true),
                        "00" => Value::Bool(false),
                        s => Value::Int(
                            s.trim()
                                .parse()
                                .map_err(|_| self.err(format!("bad INT {s:?}")))?,
                        ),
                    };
                    self.push(v);
                }
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.push(Value::Int(v));
                }
                b'K' => {
                    let v = self.u8()? as i64;
                    self.push(Value::Int(v));
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.push(Value::Int(v));
                }
                b'L' => {
                    let l = self.line()?;
                    let s = l.trim_end_matches('L');
                    let v = s
                        .parse::<i64>()
                        .map_err(|_| self.err(format!("LONG {s:?} out of range")))?;
                    self.push(Value::Int(v));
                }
                0x8a => {
                    let n = self.u8()? as u64;
                    let b = self.sized(n)?;
                    self.push(long_value(b));
                }
                0x8b => {
                    let n = self.u32()? as u64;
                    let b = self.sized(n)?;
                    self.push(long_value(b));
                }
                b'F' => {
                    let l = self.line()?;
                    let v = l
                        .trim()
                        .parse()
                        .map_err(|_| self.err(format!("bad FLOAT {l:?}")))?;
                    self.push(Value::Float(v));
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().unwrap());
                    self.push(Value::Float(v));
                }
                b'S' => {
                    let l = self.line()?;
                    let v = unquote_py_string(&l).ok_or_else(|| self.err("bad STRING literal"))?;
                    self.push(Value::Bytes(v));
                }
                b'T' => {
                    let n = self.u32()? as u64;
                    let b = self.sized(n)?;
                    self.push(Value::Bytes(b));
                }
                b'U' => {
                    let n = self.u8()? as u64;
                    let b = self.sized(n)?;
                    self.push(Value::Bytes(b));
                }
                b'B' => {
                    let n = self.u32()? as u64;
                    let b = self.sized(n)?;
                    self.push(Value::Bytes(b));
                }
                b'C' => {
                    let n = self.u8()? as u64;
                    let b = self.sized(n)?;
                    self.push(Value::Bytes(b));
                }
                0x8e | 0x96 => {
                    let n = self.u64()?;
                    let b = self.sized(n)?;
                    self.push(Value::Bytes(b));
                }
                b'V' => {
                    let l = self.line()?;
                    self.push(Value::Str(raw_unicode_unescape(&l)));
                }
                b'X' => {
                    let n = self.u32()? as u64;
                    let s = self.utf8(n)?;
                    self.push(Value::Str(s));
                }
                0x8c => {
                    let n = self.u8()? as u64;
                    let s = self.utf8(n)?;
                    self.push(Value::Str(s));
                }
                0x8d => {
                    let n = self.u64()?;
                    let s = self.utf8(n)?;
                    self.push(Value::Str(s));
                }
                b')' => self.push(Value::Tuple(vec![])),
                b't' => {
                    let items = self.pop_mark()?;
                    let d = Self::depth_of(&items);
                    self.push_nested(Value::Tuple(items.into_iter().map(|(v, _)| v).collect()), d)?;
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    let d = Self::depth_of(&items);
                    self.push_nested(Value::Tuple(items.into_iter().map(|(v, _)| v).collect()), d)?;
                }
                b']' => self.push(Value::List(vec![])),
                b'l' => {
                    let items = self.pop_mark()?;
                    let d = Self::depth_of(&items);
                    self.push_nested(Value::List(items.into_iter().map(|(v, _)| v).collect()), d)?;
                }
                b'a' => {
                    let item = self.pop()?;
                    self.extend_top(vec![item])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.extend_top(items)?;
                }
                b'}' => self.push(Value::Dict(vec![])),
                b'd' => {
                    let items = self.pop_mark()?;
                    let d = Self::depth_of(&items);
                    let dict = self.pairs(items)?;
                    self.push_nested(Value::Dict(dict), d)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.extend_top(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.extend_top(items)?;
                }
                0x8f => self.push(Value::Set(vec![])),
                0x90 => {
                    let items = self.pop_mark()?;
                    self.extend_top(items)?;
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    let d = Self::depth_of(&items);
                    self.push_nested(Value::Set(items.into_iter().map(|(v, _)| v).collect()), d)?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.global(module, name)?;
                }
                0x93 => {
                    let (name, _) = self.pop()?;
                    let (module, _) = self.pop()?;
                    let (Value::Str(module), Value::Str(name)) = (module, name) else {
                        return Err(self.err("STACK_GLOBAL needs two strings"));
                    };
                    self.global(module, name)?;
                }
                b'R' => {
                    let (args, da) = self.pop()?;
                    let (func, df) = self.pop()?;
                    if func.as_global() == Some(("collections", "OrderedDict"))
                        && args.as_seq().is_some_and(|a| a.is_empty())
                    {
                        // Its items follow as SETITEMS: an ordinary dict keeps them in order.
                        self.push(Value::Dict(vec![]));
                        continue;
                    }
                    let v = Value::Reduce {
                        func: Box::new(func),
                        args: Box::new(args),
                    };
                    self.push_nested(v, da.max(df) + 1)?;
                }
                0x81 => {
                    let (args, da) = self.pop()?;
                    let (class, dc) = self.pop()?;
                    let v = Value::Object {
                        class: Box::new(class),
                        args: Box::new(args),
                    };
                    self.push_nested(v, da.max(dc) + 1)?;
                }
                0x92 => {
                    let (_kwargs, dk) = self.pop()?;
                    let (args, da) = self.pop()?;
                    let (class, dc) = self.pop()?;
                    let v = Value::Object {
                        class: Box::new(class),
                        args: Box::new(args),
                    };
                    self.push_nested(v, da.max(dc).max(dk) + 1)?;
                }
                b'b' => {
                    let (state, ds) = self.pop()?;
                    let (obj, dob) = self.pop()?;
                    let v = Value::Build {
                        obj: Box::new(obj),
                        state: Box::new(state),
                    };
                    self.push_nested(v, ds.max(dob) + 1)?;
                }
                b'p' => {
                    let l = self.line()?;
                    let idx = l.trim().parse().map_err(|_| self.err("bad PUT index"))?;
                    self.memo_put(idx)?;
                }
                b'q' => {
                    let idx = self.u8()? as u32;
                    self.memo_put(idx)?;
                }
                b'r' => {
                    let idx = self.u32()?;
                    self.memo_put(idx)?;
                }
                0x94 => {
                    let idx = self.memo.len() as u32;
                    self.memo_put(idx)?;
                }
                b'g' => {
                    let l = self.line()?;
                    let idx = l.trim().parse().map_err(|_| self.err("bad GET index"))?;
                    self.memo_get(idx)?;
                }
                b'h' => {
                    let idx = self.u8()? as u32;
                    self.memo_get(idx)?;
                }
                b'j' => {
                    let idx = self.u32()?;
                    self.memo_get(idx)?;
                }
                b'i' | b'o' => {
                    return Err(
                        self.err("INST/OBJ opcodes (old-style class calls) are not supported")
                    );
                }
                b'P' | b'Q' => return Err(self.err("persistent ids are not supported")),
                0x82..=0x84 => return Err(self.err("extension registry opcodes are not supported")),
                0x97 | 0x98 => return Err(self.err("out-of-band buffers are not supported")),
                other => return Err(self.err(format!("unknown opcode 0x{other:02x}"))),
            }
        }
    }

    fn utf8(&mut self, n: u64) -> Result<String> {
        let b = self.sized(n)?;
        String::from_utf8(b).map_err(|_| self.err("string is not valid UTF-8"))
    }

    fn pairs(&self, items: Vec<(Value, usize)>) -> Result<Vec<(Value, Value)>> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err("odd number of items for a dict"));
        }
        let mut it = items.into_iter().map(|(v, _)| v);
        let mut out = Vec::new();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            out.push((k, v));
        }
        Ok(out)
    }

    /// APPEND(S) / SETITEM(S) / ADDITEMS onto the container at the top of the stack.
    fn extend_top(&mut self, items: Vec<(Value, usize)>) -> Result<()> {
        let item_depth = items.iter().map(|(_, d)| *d).max().unwrap_or(0);
        let pos = self.pos;
        let (top, depth) = self.top_mut()?;
        let new_depth = (*depth).max(item_depth + 1);
        if new_depth > MAX_DEPTH {
            return Err(FormatError::malformed(format!(
                "pickle, byte {pos}: nesting deeper than {MAX_DEPTH}"
            )));
        }
        *depth = new_depth;
        match top {
            Value::List(v) | Value::Set(v) => v.extend(items.into_iter().map(|(v, _)| v)),
            Value::Dict(d) => {
                if !items.len().is_multiple_of(2) {
                    return Err(FormatError::malformed(format!(
                        "pickle, byte {pos}: odd number of items for a dict"
                    )));
                }
                let mut it = items.into_iter().map(|(v, _)| v);
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            // `obj.append` / `obj[k] = v` on an object being built: keep it as state.
            other => {
                return Err(FormatError::malformed(format!(
                    "pickle, byte {pos}: cannot add items to a {}",
                    other.kind()
                )));
            }
        }
        Ok(())
    }
}

fn long_value(b: Vec<u8>) -> Value {
    if b.is_empty() {
        return Value::Int(0);
    }
    if b.len() <= 8 {
        let neg = b[b.len() - 1] & 0x80 != 0;
        let mut buf = [if neg { 0xff } else { 0 }; 8];
        buf[..b.len()].copy_from_slice(&b);
        return Value::Int(i64::from_le_bytes(buf));
    }
    Value::BigInt(b)
}

/// Python-2 `repr` string literal ('...' or "...") with backslash escapes.
fn unquote_py_string(s: &str) -> Option<Vec<u8>> {
    let s = s.trim_end();
    let q = s.chars().next()?;
    if (q != '\'' && q != '"') || s.len() < 2 || !s.ends_with(q) {
        return None;
    }
    let body = &s[1..s.len() - 1];
    let mut out = Vec::new();
    let mut chars = body.chars().peekable();
    while let Some(c) = chars.next() {
        if c != '\\' {
            out.push(c as u32 as u8);
            continue;
        }
        match chars.next()? {
            'n' => out.push(b'\n'),
            't' => out.push(b'\t'),
            'r' => out.push(b'\r'),
            '\\' => out.push(b'\\'),
            '\'' => out.push(b'\''),
            '"' => out.push(b'"'),
            'x' => {
                let h: String = [chars.next()?, chars.next()?].iter().collect();
                out.push(u8::from_str_radix(&h, 16).ok()?);
            }
            d @ '0'..='7' => {
                let mut v = d.to_digit(8)?;
                for _ in 0..2 {
                    match chars.peek() {
                        Some(c @ '0'..='7') => {
                            v = v * 8 + c.to_digit(8)?;
                            chars.next();
                        }
                        _ => break,
                    }
                }
                out.push(v as u8);
            }
            other => {
                out.push(b'\\');
                out.push(other as u32 as u8);
            }
        }
    }
    Some(out)
}

/// The `raw-unicode-escape` decoding used by protocol-0 `UNICODE`.
fn raw_unicode_unescape(s: &str) -> String {
    let mut out = String::new();
    let chars: Vec<char> = s.chars().collect();
    let mut i = 0;
    while i < chars.len() {
        if chars[i] == '\\' && i + 1 < chars.len() && (chars[i + 1] == 'u' || chars[i + 1] == 'U') {
            let n = if chars[i + 1] == 'u' { 4 } else { 8 };
            if i + 2 + n <= chars.len() {
                let hex: String = chars[i + 2..i + 2 + n].iter().collect();
                if let Some(c) = u32::from_str_radix(&hex, 16).ok().and_then(char::from_u32) {
                    out.push(c);
                    i += 2 + n;
                    continue;
                }
            }
        }
        out.push(chars[i]);
        i += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn allow() -> AllowList {
        AllowList::numpy()
    }

    #[test]
    fn protocol2_dict_of_python2_strings() {
        // pickle.dumps({'a': 1, 'b': [1.5, None, True]}, protocol=2) in Python 2:
        let bytes = b"\x80\x02}q\x00(U\x01aq\x01K\x01U\x01bq\x02]q\x03(G?\xf8\x00\x00\x00\x00\x00\x00N\x88eu.";
        let v = read_pickle(bytes, &allow()).unwrap();
        assert_eq!(v.get("a"), Some(&Value::Int(1)));
        assert_eq!(
            v.get("b"),
            Some(&Value::List(vec![
                Value::Float(1.5),
                Value::None,
                Value::Bool(true)
            ]))
        );
        assert_eq!(v.keys(), vec!["a", "b"]);
    }

    #[test]
    fn protocol4_frames_and_stack_global() {
        // pickle.dumps(set([1]), protocol=4) in Python 3:
        let bytes = b"\x80\x04\x95\x09\x00\x00\x00\x00\x00\x00\x00\x8f\x94(K\x01\x90.";
        assert_eq!(
            read_pickle(bytes, &allow()).unwrap(),
            Value::Set(vec![Value::Int(1)])
        );
        // STACK_GLOBAL of an allowed global: numpy.dtype
        let bytes = b"\x80\x04\x8c\x05numpy\x8c\x05dtype\x93.";
        assert_eq!(
            read_pickle(bytes, &allow()).unwrap().as_global(),
            Some(("numpy", "dtype"))
        );
    }

    #[test]
    fn forbidden_globals_are_named_and_never_run() {
        // pickle.dumps of os.system('echo pwned') via __reduce__, protocol 2 and 4.
        let p2 = b"\x80\x02cposix\nsystem\nq\x00U\x0aecho pwnedq\x01\x85q\x02Rq\x03.";
        match read_pickle(p2, &allow()) {
            Err(FormatError::ForbiddenGlobal { module, name }) => {
                assert_eq!((module.as_str(), name.as_str()), ("posix", "system"))
            }
            other => panic!("{other:?}"),
        }
        let p4 = b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93\x8c\x031+1\x85R.";
        let e = read_pickle(p4, &allow()).unwrap_err();
        assert!(e.to_string().contains("builtins.eval"), "{e}");
    }

    #[test]
    fn copies_of_memoised_values_are_bounded() {
        // Found by fuzzing: each level holds two copies of the previous one, so 64 levels
        // in under 500 bytes would build 2^64 nodes.
        let mut p = vec![0x80, 2, b']', b'q', 0];
        for level in 0u8..64 {
            p.extend_from_slice(&[b'(', b'h', level, b'h', level, b'l', b'q', level + 1]);
        }
        p.push(b'.');
        let err = read_pickle(&p, &AllowList::numpy())
            .unwrap_err()
            .to_string();
        assert!(err.contains("decompression bomb"), "{err}");
        // A handful of shared references, as real files have, is fine.
        let mut ok = vec![0x80, 2, b']', b'q', 0, b'('];
        ok.extend(std::iter::repeat_n([b'h', 0], 100).flatten());
        ok.extend_from_slice(b"l.");
        let v = read_pickle(&ok, &AllowList::numpy()).unwrap();
        assert_eq!(v.as_seq().map(<[Value]>::len), Some(100));
    }

    #[test]
    fn repeated_dict_keys_keep_the_last_value() {
        // {"a": 1, "b": 2, "a": 3} built with SETITEMS.
        let p =
            b"\x80\x02}(X\x01\x00\x00\x00aK\x01X\x01\x00\x00\x00bK\x02X\x01\x00\x00\x00aK\x03u.";
        let v = read_pickle(p, &AllowList::numpy()).unwrap();
        assert_eq!(v.get("a").and_then(Value::as_int), Some(3));
        assert_eq!(v.keys(), vec!["a".to_string(), "b".to_string()]);
    }

    #[test]
    fn hostile_lengths_and_nesting() {
        // BINBYTES claiming 4 GB in a tiny stream.
        let e = read_pickle(b"\x80\x03B\xff\xff\xff\xff.", &allow()).unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        // 100k nested lists.
        let mut deep = b"\x80\x02".to_vec();
        deep.extend(std::iter::repeat_n(b']', 100_000));
        deep.extend(std::iter::repeat_n(b'a', 99_999));
        deep.push(b'.');
        assert!(
            read_pickle(&deep, &allow())
                .unwrap_err()
                .to_string()
                .contains("nesting")
        );
        // Garbage and truncation.
        assert!(read_pickle(b"", &allow()).is_err());
        assert!(read_pickle(b"\x80\x02}q\x00(U\x01a", &allow()).is_err());
        assert!(read_pickle(b"\x80\x02h\x05.", &allow()).is_err());
        assert!(read_pickle(b"\x80\x02\xff.", &allow()).is_err());
        assert!(read_pickle(b"\x80\x02a.", &allow()).is_err());
    }

    #[test]
    fn text_protocol0() {
        // pickle.dumps([1, 'x', u'\u00e9', 2.5], protocol=0) in Python 2
        let bytes = b"(lp0\nI1\naS'x'\np1\naV\\u00e9\np2\naF2.5\na.";
        let v = read_pickle(bytes, &allow()).unwrap();
        assert_eq!(
            v,
            Value::List(vec![
                Value::Int(1),
                Value::Bytes(b"x".to_vec()),
                Value::Str("é".into()),
                Value::Float(2.5)
            ])
        );
    }
}
