//! Which OS key each of dualdrive's keys presses: an X11 keysym and a Windows hardware scancode
//! (PS/2 set 1, `0xE0xx` for extended keys) per key.
//!
//! Inline form: `w=W,a=A,s=S,d=D,space=space` (our key = a key name), where a key name is a
//! letter, a digit, `space`, `up`/`down`/`left`/`right`, `enter`, `shift`, `ctrl`, `alt`, `tab`,
//! `esc`, or explicit codes `keysym:0x77`, `scancode:0x11`, `keysym:0x77/scancode:0x11`.
//! Unnamed keys keep their defaults. A file holds the same as JSON (`{"w": "up", "space":
//! "keysym:0x20/scancode:0x39"}`) or as `key = "name"` lines (a TOML subset; `#` comments).

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use crate::{Key, KeyError};

/// One OS key: what to send on X11 and on Windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OsKey {
    pub keysym: u32,
    pub scancode: u16,
}

/// Key names → (X11 keysym, Windows set-1 scancode).
const NAMED: &[(&str, u32, u16)] = &[
    ("space", 0x0020, 0x39),
    ("enter", 0xff0d, 0x1C),
    ("tab", 0xff09, 0x0F),
    ("esc", 0xff1b, 0x01),
    ("shift", 0xffe1, 0x2A),
    ("ctrl", 0xffe3, 0x1D),
    ("alt", 0xffe9, 0x38),
    ("up", 0xff52, 0xE048),
    ("down", 0xff54, 0xE050),
    ("left", 0xff51, 0xE04B),
    ("right", 0xff53, 0xE04D),
];

/// Set-1 scancodes of the letters a..z.
const LETTER_SCANCODES: [u16; 26] = [
    0x1E, 0x30, 0x2E, 0x20, 0x12, 0x21, 0x22, 0x23, 0x17, 0x24, 0x25, 0x26, 0x32, 0x31, 0x18, 0x19,
    0x10, 0x13, 0x1F, 0x14, 0x16, 0x2F, 0x11, 0x2D, 0x15, 0x2C,
];
/// Set-1 scancodes of the digits 0..9.
const DIGIT_SCANCODES: [u16; 10] = [0x0B, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0A];

fn parse_number(text: &str) -> Option<u32> {
    let t = text.trim();
    match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u32::from_str_radix(hex, 16).ok(),
        None => t.parse().ok(),
    }
}

impl OsKey {
    /// Resolves a key name or explicit codes (see the module docs).
    pub fn parse(name: &str) -> Result<Self, KeyError> {
        let bad = |reason: &str| KeyError::BadKeyName {
            name: name.to_string(),
            reason: reason.to_string(),
        };
        let n = name.trim();
        if n.contains(':') {
            let (mut keysym, mut scancode) = (None, None);
            for part in n.split('/') {
                let (kind, value) = part
                    .split_once(':')
                    .ok_or_else(|| bad("expected kind:value"))?;
                let v = parse_number(value).ok_or_else(|| bad("code is not a number"))?;
                match kind.trim().to_ascii_lowercase().as_str() {
                    "keysym" => keysym = Some(v),
                    "scancode" => {
                        scancode = Some(u16::try_from(v).map_err(|_| bad("scancode above 0xffff"))?)
                    }
                    _ => return Err(bad("code kind must be keysym or scancode")),
                }
            }
            // A code given for one platform only: the other is looked up from the keysym's
            // name where possible, else left 0 (refused when that platform sends it).
            return Ok(OsKey {
                keysym: keysym.unwrap_or(0),
                scancode: scancode.unwrap_or(0),
            });
        }
        let lower = n.to_ascii_lowercase();
        if let Some((_, keysym, scancode)) = NAMED.iter().find(|(k, _, _)| *k == lower) {
            return Ok(OsKey {
                keysym: *keysym,
                scancode: *scancode,
            });
        }
        let mut chars = lower.chars();
        if let (Some(c), None) = (chars.next(), chars.next()) {
            if c.is_ascii_lowercase() {
                return Ok(OsKey {
                    keysym: c as u32,
                    scancode: LETTER_SCANCODES[(c as u8 - b'a') as usize],
                });
            }
            if c.is_ascii_digit() {
                return Ok(OsKey {
                    keysym: c as u32,
                    scancode: DIGIT_SCANCODES[(c as u8 - b'0') as usize],
                });
            }
        }
        Err(bad("unknown key name (a letter, a digit, space, up, down, left, right, enter, shift, ctrl, alt, tab, esc, or keysym:0x../scancode:0x..)"))
    }
}

impl fmt::Display for OsKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "keysym:{:#x}/scancode:{:#x}", self.keysym, self.scancode)
    }
}

/// Our five keys → OS keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KeyMap {
    keys: [OsKey; 5],
}

impl Default for KeyMap {
    /// W, A, S, D and space themselves (GTA V's default driving keys).
    fn default() -> Self {
        let k = |n: &str| {
            OsKey::parse(n).unwrap_or(OsKey {
                keysym: 0,
                scancode: 0,
            })
        };
        Self {
            keys: [k("w"), k("a"), k("s"), k("d"), k("space")],
        }
    }
}

impl KeyMap {
    /// The OS key that `key` presses.
    pub fn get(&self, key: Key) -> OsKey {
        self.keys[key.index()]
    }

    pub fn set(&mut self, key: Key, os: OsKey) {
        self.keys[key.index()] = os;
    }

    /// The defaults with the inline `w=W,a=left,...` entries applied.
    pub fn parse(spec: &str) -> Result<Self, KeyError> {
        let mut map = Self::default();
        for entry in spec.split(',').map(str::trim).filter(|e| !e.is_empty()) {
            let (ours, theirs) = entry.split_once('=').ok_or_else(|| KeyError::BadKeyMap {
                source_name: "inline key map".into(),
                reason: format!("entry {entry:?} is not KEY=NAME"),
            })?;
            map.set(Key::from_name(ours)?, OsKey::parse(theirs)?);
        }
        Ok(map)
    }

    /// Reads a JSON (`.json`) or `key = "name"` lines file.
    pub fn from_file(path: &Path) -> Result<Self, KeyError> {
        let text = std::fs::read_to_string(path).map_err(|e| KeyError::BadKeyMap {
            source_name: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let bad = |reason: String| KeyError::BadKeyMap {
            source_name: path.display().to_string(),
            reason,
        };
        let mut map = Self::default();
        if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"))
        {
            let entries: BTreeMap<String, String> =
                serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
            for (ours, theirs) in entries {
                map.set(Key::from_name(&ours)?, OsKey::parse(&theirs)?);
            }
        } else {
            for (i, line) in text.lines().enumerate() {
                let line = line.split('#').next().unwrap_or("").trim();
                if line.is_empty() {
                    continue;
                }
                let (ours, theirs) = line.split_once('=').ok_or_else(|| {
                    bad(format!("line {}: {line:?} is not key = \"name\"", i + 1))
                })?;
                let theirs = theirs.trim().trim_matches('"');
                map.set(
                    Key::from_name(ours.trim().trim_matches('"'))?,
                    OsKey::parse(theirs)?,
                );
            }
        }
        Ok(map)
    }

    /// `arg` is a file when one exists at that path, else an inline map.
    pub fn load(arg: &str) -> Result<Self, KeyError> {
        let path = Path::new(arg);
        if path.is_file() {
            Self::from_file(path)
        } else {
            Self::parse(arg)
        }
    }
}

impl fmt::Display for KeyMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let parts: Vec<String> = Key::ALL
            .iter()
            .map(|k| format!("{}={}", k.name(), self.get(*k)))
            .collect();
        f.write_str(&parts.join(","))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_wasd_space_with_scancodes() {
        let m = KeyMap::default();
        assert_eq!(
            m.get(Key::W),
            OsKey {
                keysym: 0x77,
                scancode: 0x11
            }
        );
        assert_eq!(
            m.get(Key::A),
            OsKey {
                keysym: 0x61,
                scancode: 0x1E
            }
        );
        assert_eq!(
            m.get(Key::S),
            OsKey {
                keysym: 0x73,
                scancode: 0x1F
            }
        );
        assert_eq!(
            m.get(Key::D),
            OsKey {
                keysym: 0x64,
                scancode: 0x20
            }
        );
        assert_eq!(
            m.get(Key::Space),
            OsKey {
                keysym: 0x20,
                scancode: 0x39
            }
        );
    }

    #[test]
    fn inline_map_overrides_only_named_keys() {
        let m = KeyMap::parse("w=up, a=LEFT,space=keysym:0xff0d/scancode:0x1c").expect("parse");
        assert_eq!(
            m.get(Key::W),
            OsKey {
                keysym: 0xff52,
                scancode: 0xE048
            }
        );
        assert_eq!(m.get(Key::A).keysym, 0xff51);
        assert_eq!(m.get(Key::S), KeyMap::default().get(Key::S));
        assert_eq!(
            m.get(Key::Space),
            OsKey {
                keysym: 0xff0d,
                scancode: 0x1c
            }
        );
        assert_eq!(
            KeyMap::parse("w=W,a=A,s=S,d=D,space=space").ok(),
            Some(KeyMap::default())
        );
    }

    #[test]
    fn bad_maps_name_the_problem() {
        let e = KeyMap::parse("x=W").unwrap_err().to_string();
        assert!(e.contains("\"x\""), "{e}");
        let e = KeyMap::parse("w=banana").unwrap_err().to_string();
        assert!(e.contains("banana"), "{e}");
        let e = KeyMap::parse("w").unwrap_err().to_string();
        assert!(e.contains("KEY=NAME"), "{e}");
        assert!(KeyMap::parse("w=scancode:0x1ffff").is_err());
    }

    #[test]
    fn files_in_json_and_lines() {
        let dir = std::env::temp_dir().join(format!("os-keys-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let json = dir.join("map.json");
        std::fs::write(&json, r#"{"w": "i", "s": "k"}"#).expect("write");
        let m = KeyMap::load(json.to_str().expect("utf8")).expect("json map");
        assert_eq!(m.get(Key::W).keysym, 'i' as u32);
        assert_eq!(m.get(Key::S).scancode, 0x25);
        let toml = dir.join("map.toml");
        std::fs::write(&toml, "# GTA V on a keypad\nw = \"8\"\nspace = \"enter\"\n")
            .expect("write");
        let m = KeyMap::load(toml.to_str().expect("utf8")).expect("toml map");
        assert_eq!(
            m.get(Key::W),
            OsKey {
                keysym: '8' as u32,
                scancode: 0x09
            }
        );
        assert_eq!(m.get(Key::Space).keysym, 0xff0d);
        std::fs::write(&toml, "w: 8\n").expect("write");
        assert!(KeyMap::load(toml.to_str().expect("utf8")).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
