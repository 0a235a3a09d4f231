//! Golden tests: pickles and `.npy` files written by CPython 3.11 + numpy 2.4
//! (`xtask/golden/formats_fixtures.py`), with the values numpy itself reported.

use std::path::{Path, PathBuf};

use toch_formats::{AllowList, FormatError, Value, array_of, read_npy, read_pickle};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/golden/formats")
}

fn expected() -> serde_json::Value {
    let p = dir().join("expected.json");
    serde_json::from_str(
        &std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())),
    )
    .unwrap()
}

#[test]
fn arrays_in_every_protocol() {
    let exp = expected();
    let mut n = 0;
    for (name, want) in exp.as_object().unwrap() {
        if !(name.starts_with("array_") || name.starts_with("scalar_")) {
            continue;
        }
        let bytes = std::fs::read(dir().join(name)).unwrap();
        let v = read_pickle(&bytes, &AllowList::numpy()).unwrap_or_else(|e| panic!("{name}: {e}"));
        let a = array_of(&v).unwrap_or_else(|e| panic!("{name}: {e}"));
        let shape: Vec<usize> = want["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(a.shape, shape, "{name}");
        let values: Vec<f64> = want["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_f64().unwrap())
            .collect();
        assert_eq!(a.to_f64().unwrap(), values, "{name}");
        n += 1;
    }
    assert_eq!(n, 36, "7 arrays x 5 protocols + 1 scalar");
}

#[test]
fn dicts_sets_and_text() {
    let bytes = std::fs::read(dir().join("dict_set_p2.pkl")).unwrap();
    let v = read_pickle(&bytes, &AllowList::numpy()).unwrap();
    assert_eq!(v.get("a"), Some(&Value::Int(1)));
    assert_eq!(
        v.get("u").and_then(Value::as_text).as_deref(),
        Some("h\u{e9}")
    );
    let set = v.get("s").unwrap();
    let Value::Reduce { func, args } = set else {
        panic!("{set:?}")
    };
    // Python 3 writes the Python-2 name at protocol 2.
    assert_eq!(func.as_global(), Some(("__builtin__", "set")));
    assert_eq!(
        args.as_seq().unwrap()[0],
        Value::List(vec![Value::Int(3), Value::Int(4)])
    );
    assert_eq!(
        v.get("l"),
        Some(&Value::List(vec![
            Value::Float(1.5),
            Value::None,
            Value::Bool(true)
        ]))
    );
}

#[test]
fn object_array_npy() {
    let bytes = std::fs::read(dir().join("object_dict.npy")).unwrap();
    let a = read_npy(&bytes).unwrap();
    let (shape, items) = a.object_items(&AllowList::numpy()).unwrap();
    assert!(shape.is_empty());
    let dict = &items[0];
    assert_eq!(
        dict.get("vtemp").and_then(Value::as_text).as_deref(),
        Some("x.ply")
    );
    let transl = array_of(dict.get("params").unwrap().get("transl").unwrap()).unwrap();
    assert_eq!(transl.shape, vec![2, 3]);
    assert_eq!(transl.to_f32().unwrap(), vec![0.0; 6]);
}

/// Pickles that would run code in Python are refused, naming the global; nothing runs.
#[test]
fn code_execution_is_refused() {
    let exp = expected();
    let mut n = 0;
    for (name, want) in exp.as_object().unwrap() {
        let Some(global) = want.get("forbidden").and_then(|g| g.as_str()) else {
            continue;
        };
        let bytes = std::fs::read(dir().join(name)).unwrap();
        match read_pickle(&bytes, &AllowList::numpy()) {
            Err(e @ FormatError::ForbiddenGlobal { .. }) => {
                let msg = e.to_string();
                assert!(
                    msg.contains(global) || (global == "Popen" && msg.contains("subprocess")),
                    "{name}: {msg}"
                );
            }
            other => panic!("{name}: expected a refusal, got {other:?}"),
        }
        n += 1;
    }
    assert_eq!(n, 5);
}
