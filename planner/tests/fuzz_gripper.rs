//! Fuzzing `Gripper::from_toml`, the decoder behind `--grippers-dir`, `graspctl validate` and
//! the simulator's `--gripper FILE`: on arbitrary text, on TOML-shaped token soup, and on the
//! built-in grippers' own TOML with numbers replaced by extremes (0, negative, huge, 1e-300,
//! NaN and infinity spelled out), list entries and finger tables duplicated, lines dropped or
//! repeated, and the text truncated. It never panics, returns in time, allocates in
//! proportion to the text, and what it accepts is a gripper the planner can use.
//!
//! `GRASP_FUZZ_CASES=N` runs N cases per property instead of the default.
#![allow(
    clippy::unwrap_used,
    reason = "test fixtures: a failed unwrap is a failed test"
)]

#[path = "fuzz_support/mod.rs"]
mod fuzz_support;

use std::fmt::Write as _;

use fuzz_support::{bounded, config};
use grasp_planner::gripper::MAX_SURFACE_POINTS;
use grasp_planner::{Gripper, catalogue};
use proptest::prelude::*;

/// Cases per property when `GRASP_FUZZ_CASES` is unset (a built-in gripper file is 35-55 KB of TOML).
const CASES: u32 = 256;

/// Decodes `text` within the bounds and checks what an accepted gripper promises.
fn check(text: &str) {
    let decoded = bounded("Gripper::from_toml", text.as_bytes(), || {
        Gripper::from_toml(text)
    });
    let Ok(g) = decoded else {
        return;
    };
    assert!(
        0.0 <= g.d_min_m() && g.d_min_m() <= g.d0_m() && g.d0_m() <= g.d_max_m(),
        "accepted width limits {} <= {} <= {}",
        g.d_min_m(),
        g.d0_m(),
        g.d_max_m()
    );
    assert!(
        g.fingers().len() >= 2,
        "accepted {} fingers",
        g.fingers().len()
    );
    let n = g.surface().len();
    assert!(
        (1..=MAX_SURFACE_POINTS).contains(&n),
        "accepted {n} surface points"
    );
    assert!(
        g.surface()
            .iter()
            .all(|s| s.p.iter().chain(s.n.iter()).all(|c| c.is_finite())),
        "accepted a non-finite contact point or normal"
    );
    // What the planner accepts it writes back as a file that reads as the same gripper.
    let again = g.to_toml().unwrap();
    assert_eq!(Gripper::from_toml(&again).unwrap(), g, "no round trip");
}

/// Number literals a file might hold in place of a sane one, all valid TOML: zero, signs,
/// the limits of f64 and i64, subnormals, NaN and infinity, integers where floats are
/// expected.
const EXTREME_NUMBERS: &[&str] = &[
    "0",
    "-0",
    "0.0",
    "-0.0",
    "-1",
    "-0.01",
    "1",
    "1e-300",
    "-1e-300",
    "5e-324",
    "2.2250738585072014e-308",
    "1e300",
    "-1e300",
    "1e308",
    "1.7976931348623157e308",
    "4e9",
    "4294967296",
    "9223372036854775807",
    "-9223372036854775808",
    "nan",
    "+nan",
    "-nan",
    "inf",
    "+inf",
    "-inf",
    "1_000",
    "0x10",
];

/// Text in place of a number that TOML or the schema refuses: out of range, misspelt
/// NaN and infinity, half a number, another type.
const MALFORMED_NUMBERS: &[&str] = &[
    "1e309",
    "18446744073709551616",
    "NaN",
    "Infinity",
    "1e",
    ".5",
    "1.",
    "\"0.01\"",
    "true",
    "[]",
    "{}",
];

fn extreme_number() -> impl Strategy<Value = &'static str> {
    prop_oneof![
        6 => prop::sample::select(EXTREME_NUMBERS),
        1 => prop::sample::select(MALFORMED_NUMBERS),
    ]
}

/// Byte ranges of the number literals in `text` (a run of digits, signs, dots and
/// exponents that starts with a digit or a sign followed by one).
fn numbers(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let starts =
            b[i].is_ascii_digit() || (b[i] == b'-' && b.get(i + 1).is_some_and(u8::is_ascii_digit));
        let inside_word = i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        if starts && !inside_word {
            let end = (i + 1..b.len())
                .find(|&k| !(b[k].is_ascii_digit() || b"+-.eE".contains(&b[k])))
                .unwrap_or(b.len());
            out.push((i, end));
            i = end;
        } else {
            i += 1;
        }
    }
    out
}

/// One edit of a gripper file; indices are taken modulo what the text holds.
#[derive(Debug, Clone)]
enum Edit {
    /// Replace the k-th number literal.
    Number(usize, &'static str),
    /// Replace every number on the k-th line that holds one (a whole vector or list).
    LineNumbers(usize, &'static str),
    /// Repeat the k-th inner list entry (`[x, y, z]` of a points or normals list) n times.
    RepeatEntry(usize, usize),
    /// Repeat the last finger table n times.
    RepeatFinger(usize),
    /// Repeat or drop the k-th line.
    RepeatLine(usize),
    DropLine(usize),
    /// Replace the k-th word (key, kind or boolean) with another the schema knows.
    Word(usize, &'static str),
    /// Cut the text at this fraction of its length.
    Truncate(f64),
}

const WORDS: &[&str] = &[
    "name",
    "kind",
    "box",
    "hull",
    "mesh",
    "points_m",
    "normals",
    "surface",
    "fingers",
    "palm",
    "collision",
    "coupling",
    "axis",
    "spacing_m",
    "triangles",
    "vertices_m",
    "d_min_m",
    "d0_m",
    "center_m",
    "half_extents_m",
    "x",
    "",
];

fn edit() -> impl Strategy<Value = Edit> {
    let index = any::<usize>();
    prop_oneof![
        4 => (index, extreme_number()).prop_map(|(k, v)| Edit::Number(k, v)),
        2 => (index, extreme_number()).prop_map(|(k, v)| Edit::LineNumbers(k, v)),
        2 => (index, prop_oneof![1..4usize, Just(1000), Just(MAX_SURFACE_POINTS)])
            .prop_map(|(k, n)| Edit::RepeatEntry(k, n)),
        2 => prop_oneof![1..3usize, Just(15), Just(16)].prop_map(Edit::RepeatFinger),
        1 => index.prop_map(Edit::RepeatLine),
        1 => index.prop_map(Edit::DropLine),
        1 => (index, prop::sample::select(WORDS)).prop_map(|(k, w)| Edit::Word(k, w)),
        1 => (0.0..1.0f64).prop_map(Edit::Truncate),
    ]
}

/// The longest text an edit may make: repeated entries and fingers can multiply, and past
/// this the case would measure the parser's speed on megabytes rather than find a bug.
const MAX_EDITED_BYTES: usize = 2 << 20;

/// `text` with `edit` applied, or unchanged where the result would exceed
/// [`MAX_EDITED_BYTES`].
fn apply(text: &str, edit: &Edit) -> String {
    let out = edited(text, edit);
    if out.len() > MAX_EDITED_BYTES {
        text.to_owned()
    } else {
        out
    }
}

fn edited(text: &str, edit: &Edit) -> String {
    let line_spans = || {
        let mut start = 0;
        text.split_inclusive('\n')
            .map(|l| {
                let span = (start, start + l.len());
                start += l.len();
                span
            })
            .collect::<Vec<_>>()
    };
    let splice = |(a, b): (usize, usize), with: &str| format!("{}{with}{}", &text[..a], &text[b..]);
    match *edit {
        Edit::Number(k, v) => {
            let spans = numbers(text);
            if spans.is_empty() {
                return text.to_owned();
            }
            splice(spans[k % spans.len()], v)
        }
        Edit::LineNumbers(k, v) => {
            let lines: Vec<_> = line_spans()
                .into_iter()
                .filter(|&(a, b)| !numbers(&text[a..b]).is_empty())
                .collect();
            if lines.is_empty() {
                return text.to_owned();
            }
            let (a, b) = lines[k % lines.len()];
            let mut line = text[a..b].to_owned();
            for &(x, y) in numbers(&text[a..b]).iter().rev() {
                line.replace_range(x..y, v);
            }
            splice((a, b), &line)
        }
        Edit::RepeatEntry(k, n) => {
            // An inner entry ends where "], [" or "]]" follows it.
            let ends: Vec<usize> = text.match_indices("], [").map(|(i, _)| i + 1).collect();
            if ends.is_empty() {
                return text.to_owned();
            }
            let end = ends[k % ends.len()];
            let start = text[..end].rfind('[').unwrap_or(0);
            let entry = format!(", {}", &text[start..end]);
            splice((end, end), &entry.repeat(n))
        }
        Edit::RepeatFinger(n) => match text.rfind("[[fingers]]") {
            Some(i) => format!("{text}\n{}", text[i..].repeat(n)),
            None => text.to_owned(),
        },
        Edit::RepeatLine(k) => {
            let lines = line_spans();
            if lines.is_empty() {
                return text.to_owned();
            }
            let (a, b) = lines[k % lines.len()];
            splice((b, b), &text[a..b])
        }
        Edit::DropLine(k) => {
            let lines = line_spans();
            if lines.is_empty() {
                return text.to_owned();
            }
            splice(lines[k % lines.len()], "")
        }
        Edit::Word(k, w) => {
            let words: Vec<(usize, usize)> = WORDS
                .iter()
                .filter(|w| !w.is_empty())
                .flat_map(|w| {
                    text.match_indices(*w)
                        .map(|(i, m)| (i, i + m.len()))
                        .collect::<Vec<_>>()
                })
                .collect();
            if words.is_empty() {
                return text.to_owned();
            }
            splice(words[k % words.len()], w)
        }
        Edit::Truncate(f) => {
            let mut cut = (text.len() as f64 * f) as usize;
            while !text.is_char_boundary(cut) {
                cut -= 1;
            }
            text[..cut].to_owned()
        }
    }
}

fn builtin_toml() -> impl Strategy<Value = String> {
    prop::sample::select(&catalogue::BUILTIN_NAMES[..])
        .prop_map(|name| catalogue::builtin(name).unwrap().to_toml().unwrap())
}

/// Tokens of the gripper schema and of TOML, for text that gets past the first character of
/// the parser.
const TOKENS: &[&str] = &[
    "name = \"g\"\n",
    "d_min_m = ",
    "d_max_m = ",
    "d0_m = ",
    "jaw_axis = ",
    "approach_axis = ",
    "[[fingers]]\n",
    "[fingers.surface]\n",
    "[fingers.surface.mesh]\n",
    "[[fingers.collision]]\n",
    "[[palm]]\n",
    "kind = \"box\"\n",
    "kind = \"hull\"\n",
    "coupling = ",
    "points_m = ",
    "normals = ",
    "triangles = ",
    "vertices_m = ",
    "spacing_m = ",
    "[",
    "]",
    "{",
    "}",
    ",",
    "=",
    ".",
    "\"",
    "'''",
    "\n",
    "[1.0, 0.0, 0.0]",
    "[0.0, 0.0, 1.0]",
    "[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]",
    "#",
];

fn token_soup() -> impl Strategy<Value = String> {
    prop::collection::vec(
        prop_oneof![prop::sample::select(TOKENS), extreme_number()],
        0..64,
    )
    .prop_map(|t| t.concat())
}

/// A small hand-written gripper with `fingers` one-point fingers alternating sides: valid
/// up to [`grasp_planner::gripper::MAX_FINGERS`], and cheap to make with thousands.
fn many_fingers(fingers: usize) -> String {
    let mut text = String::from(
        "name = \"many\"\nd_min_m = 0.01\nd_max_m = 0.03\nd0_m = 0.02\n\
         jaw_axis = [1.0, 0.0, 0.0]\napproach_axis = [0.0, 0.0, 1.0]\n",
    );
    for j in 0..fingers {
        let s = if j % 2 == 0 { -1.0 } else { 1.0 };
        write!(
            text,
            "\n[[fingers]]\nname = \"f{j}\"\ncoupling = {}\n[fingers.surface]\n\
             points_m = [[{}, 0.0, 0.0]]\nnormals = [[{}, 0.0, 0.0]]\n",
            0.5 * s,
            0.01 * s,
            -s
        )
        .unwrap();
    }
    text
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn arbitrary_text_is_refused_or_valid(text in any::<String>()) {
        check(&text);
    }

    #[test]
    fn toml_token_soup_is_refused_or_valid(text in token_soup()) {
        check(&text);
    }

    #[test]
    fn edited_builtin_grippers_are_refused_or_valid(
        text in builtin_toml(),
        edits in prop::collection::vec(edit(), 1..4),
    ) {
        let edited = edits.iter().fold(text, |t, e| apply(&t, e));
        check(&edited);
    }

    #[test]
    fn grippers_with_many_fingers_are_refused_or_valid(
        fingers in prop_oneof![0..20usize, Just(2000)],
        edit in edit(),
    ) {
        check(&apply(&many_fingers(fingers), &edit));
    }
}

#[test]
fn the_generators_make_valid_grippers_before_editing() {
    // Without this a broken fixture would make every edited case a parse error.
    for name in catalogue::BUILTIN_NAMES {
        let text = catalogue::builtin(name).unwrap().to_toml().unwrap();
        assert!(numbers(&text).len() > 100, "{name}: numbers not found");
        Gripper::from_toml(&text).unwrap();
    }
    assert_eq!(
        Gripper::from_toml(&many_fingers(16))
            .unwrap()
            .fingers()
            .len(),
        16
    );
    assert!(Gripper::from_toml(&many_fingers(2000)).is_err());
}
