//! Finished sections of `eval all`, kept in the report folder as they finish, so a full
//! report can span several sittings: a rerun reads a kept section instead of measuring it
//! again, but only one measured by the same build on the same weights, data and arguments.

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Folder of the kept sections, inside the report folder.
pub const KEPT_DIR: &str = "sections";

/// What a section's numbers depend on. Equal keys, equal numbers (up to timings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Key {
    /// SHA-256 of the running executable: another build may measure differently.
    pub build: String,
    /// Input name -> SHA-256 of the weights or data it names.
    pub inputs: BTreeMap<String, String>,
    /// The run's sizes, seed and switches.
    pub args: String,
}

impl Key {
    /// Why `self` (kept) is not `now`, in words.
    fn differs(&self, now: &Key) -> String {
        let mut why = Vec::new();
        if self.build != now.build {
            why.push("another build of drivingworld".to_string());
        }
        let names: std::collections::BTreeSet<&String> = self.inputs.keys().chain(now.inputs.keys()).collect();
        let changed: Vec<&str> = names.into_iter().filter(|n| self.inputs.get(*n) != now.inputs.get(*n)).map(|n| n.as_str()).collect();
        if !changed.is_empty() {
            why.push(format!("other {}", changed.join(", ")));
        }
        if self.args != now.args {
            why.push(format!("other arguments ({} then, {} now)", self.args, now.args));
        }
        why.join("; ")
    }
}

/// One kept section: its key, the commands that reproduce it and its result.
#[derive(Serialize, Deserialize)]
struct Entry<T> {
    key: Key,
    commands: Vec<String>,
    result: T,
}

/// The kept sections of one report folder.
pub struct Kept {
    dir: PathBuf,
    build: String,
    args: String,
    /// Every input of this run by name; a section's key holds those it reads.
    inputs: BTreeMap<String, String>,
    /// Measure every section again (`--fresh`).
    fresh: bool,
    /// Sections read back instead of measured, in order.
    pub reused: Vec<String>,
}

impl Kept {
    pub fn new(out: &Path, build: String, args: String, inputs: BTreeMap<String, String>, fresh: bool) -> Result<Self> {
        let dir = out.join(KEPT_DIR);
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Ok(Self { dir, build, args, inputs, fresh, reused: Vec::new() })
    }

    pub fn build(&self) -> &str {
        &self.build
    }

    /// The key of a section reading the inputs named `uses` (a name also stands for its
    /// numbered kin: `variant` for `variant full`, `variant no-ba`, ...).
    fn key(&self, uses: &[&str]) -> Key {
        let used = |name: &str| uses.iter().any(|u| name == *u || name.strip_prefix(u).is_some_and(|rest| rest.starts_with(' ')));
        let inputs = self.inputs.iter().filter(|(n, _)| used(n)).map(|(n, h)| (n.clone(), h.clone())).collect();
        Key { build: self.build.clone(), inputs, args: self.args.clone() }
    }

    /// Section `name`, which reads the inputs `uses`: read back when kept under its key, else
    /// measured by `measure` (which adds the commands reproducing it) and kept. A kept file
    /// that cannot be read, or was measured otherwise, is measured again and replaced: it
    /// never fails the report.
    pub fn section<T: Serialize + DeserializeOwned>(&mut self, name: &str, uses: &[&str], commands: &mut Vec<String>, measure: impl FnOnce(&mut Vec<String>) -> Result<T>) -> Result<T> {
        let key = self.key(uses);
        let file = self.dir.join(format!("{name}.json"));
        if !self.fresh && file.is_file() {
            match read::<T>(&file) {
                Ok(entry) if entry.key == key => {
                    eprintln!("[{name}] kept from an earlier run of this build on these inputs ({})", file.display());
                    commands.extend(entry.commands);
                    self.reused.push(name.to_string());
                    return Ok(entry.result);
                }
                Ok(entry) => eprintln!("[{name}] {} was measured with {}: measuring again", file.display(), entry.key.differs(&key)),
                Err(e) => eprintln!("[{name}] {} cannot be read back ({e:#}): measuring again", file.display()),
            }
        }
        let mut own = Vec::new();
        let result = measure(&mut own)?;
        let entry = Entry { key, commands: own, result: &result };
        // Written whole, then renamed: a run killed while writing leaves the old file or none.
        let tmp = file.with_extension("json.part");
        std::fs::write(&tmp, serde_json::to_vec_pretty(&entry)?).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &file).with_context(|| format!("cannot write {}", file.display()))?;
        commands.extend(entry.commands);
        Ok(result)
    }
}

fn read<T: DeserializeOwned>(file: &Path) -> Result<Entry<T>> {
    let bytes = std::fs::read(file)?;
    Ok(serde_json::from_slice(&bytes)?)
}

/// Hex SHA-256 of a file, read in pieces (the executable is large).
pub fn file_sha256(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut h = Sha256::new();
    std::io::copy(&mut f, &mut h).with_context(|| format!("reading {}", path.display()))?;
    Ok(format!("{:x}", h.finalize()))
}

/// SHA-256 of the running executable.
pub fn build_sha256() -> Result<String> {
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    file_sha256(&exe)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kept(dir: &Path, world: &str, args: &str, fresh: bool) -> Kept {
        let inputs = BTreeMap::from([("world".to_string(), world.to_string()), ("variant a".to_string(), "va".to_string()), ("gpt2".to_string(), "g".to_string())]);
        Kept::new(dir, "b".into(), args.into(), inputs, fresh).unwrap()
    }

    /// Measures section `world` (reading the world model and the variants) with value `v`,
    /// counting how often it measured.
    fn get(k: &mut Kept, v: f64, measured: &mut usize) -> f64 {
        let mut commands = Vec::new();
        let r = k
            .section("world", &["world", "variant"], &mut commands, |c| {
                *measured += 1;
                c.push("eval world".into());
                Ok(v)
            })
            .unwrap();
        assert_eq!(commands, ["eval world"], "a kept section brings its commands back");
        r
    }

    #[test]
    fn a_section_is_reused_only_under_the_same_key() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let mut n = 0;
        assert_eq!(get(&mut kept(d, "w1", "a", false), 1.0, &mut n), 1.0);
        // Same key: read back, not measured.
        let mut k = kept(d, "w1", "a", false);
        assert_eq!((get(&mut k, 2.0, &mut n), n, k.reused.clone()), (1.0, 1, vec!["world".to_string()]));
        assert_eq!(k.key(&["world", "variant"]).inputs.keys().collect::<Vec<_>>(), ["variant a", "world"], "only what it reads");
        // Inputs it does not read change nothing.
        let mut k = kept(d, "w1", "a", false);
        k.inputs.insert("gpt2".into(), "g2".into());
        assert_eq!((get(&mut k, 2.0, &mut n), n), (1.0, 1));
        // Other arguments, other weights, --fresh: measured again (and kept in its place).
        assert_eq!((get(&mut kept(d, "w1", "b", false), 3.0, &mut n), n), (3.0, 2));
        assert_eq!(kept(d, "w1", "b", false).key(&["world"]).differs(&kept(d, "w2", "b", false).key(&["world"])), "other world");
        assert_eq!((get(&mut kept(d, "w2", "b", false), 4.0, &mut n), n), (4.0, 3));
        assert_eq!((get(&mut kept(d, "w2", "b", true), 5.0, &mut n), n), (5.0, 4));
        assert_eq!((get(&mut kept(d, "w2", "b", false), 6.0, &mut n), n), (5.0, 4));
    }

    #[test]
    fn an_unreadable_kept_section_is_measured_again() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let mut n = 0;
        get(&mut kept(d, "w1", "a", false), 1.0, &mut n);
        let file = d.join(KEPT_DIR).join("world.json");
        let text = std::fs::read_to_string(&file).unwrap();
        std::fs::write(&file, &text[..text.len() / 2]).unwrap();
        assert_eq!((get(&mut kept(d, "w1", "a", false), 2.0, &mut n), n), (2.0, 2));
        // A result of another shape (an older report's) is measured again too.
        std::fs::write(&file, text.replace("1.0", "\"one\"")).unwrap();
        assert_eq!((get(&mut kept(d, "w1", "a", false), 3.0, &mut n), n), (3.0, 3));
    }
}
