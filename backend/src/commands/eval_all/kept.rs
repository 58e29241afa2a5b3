//! Finished sections of `eval all`, kept in the report folder as they finish, so a full
//! report can span several sittings: a rerun reads a kept section back instead of measuring
//! it again, but only one measured by the same build on the same inputs (weights, data,
//! sizes, seed, machine) as far as that section reads them.
//!
//! Numbers go through JSON, which has no NaN or infinity: a section holding one does not
//! read back and is measured again.

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Folder of the kept sections, inside the report folder.
pub const KEPT_DIR: &str = "sections";

/// What a section's result depends on: the build, and the inputs it reads by name (a
/// file's SHA-256 and path, or an argument's value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Key {
    /// SHA-256 of the running executable: another build may measure differently.
    pub build: String,
    pub inputs: BTreeMap<String, String>,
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
            why.push(format!("another {}", changed.join(", ")));
        }
        why.join("; ")
    }
}

/// What a section leaves besides its result.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Extras {
    /// Commands that reproduce it.
    pub commands: Vec<String>,
    /// Files it wrote into the report folder (names relative to it), kept beside it.
    pub files: Vec<String>,
}

/// One kept section.
#[derive(Serialize, Deserialize)]
struct Entry<T> {
    key: Key,
    extras: Extras,
    result: T,
}

/// The inputs of the run, read now: hashed again after each section, so one whose inputs
/// changed on disk while it ran (weights shipped mid-run) is not kept under the old ones.
pub type Inputs<'a> = Box<dyn Fn() -> Result<BTreeMap<String, String>> + 'a>;

/// The kept sections of one report folder.
pub struct Kept<'a> {
    out: PathBuf,
    build: String,
    inputs: BTreeMap<String, String>,
    inputs_now: Inputs<'a>,
    /// Measure every section again (`--fresh`).
    fresh: bool,
    /// Sections read back instead of measured, in order.
    pub reused: Vec<String>,
}

impl<'a> Kept<'a> {
    pub fn new(out: &Path, build: String, inputs_now: Inputs<'a>, fresh: bool) -> Result<Self> {
        let dir = out.join(KEPT_DIR);
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let inputs = inputs_now()?;
        Ok(Self { out: out.to_path_buf(), build, inputs, inputs_now, fresh, reused: Vec::new() })
    }

    pub fn build(&self) -> &str {
        &self.build
    }

    /// The key of a section reading `uses`: input names, where a group name (`variant`)
    /// stands for all its members (`variant/full`, `variant/no-ba`, ...).
    fn key(&self, inputs: &BTreeMap<String, String>, uses: &[&str]) -> Key {
        let used = |name: &str| uses.iter().any(|u| name == *u || name.split_once('/').is_some_and(|(group, _)| group == *u));
        let inputs = inputs.iter().filter(|(n, _)| used(n)).map(|(n, v)| (n.clone(), v.clone())).collect();
        Key { build: self.build.clone(), inputs }
    }

    fn entry_file(&self, name: &str) -> PathBuf {
        self.out.join(KEPT_DIR).join(format!("{name}.json"))
    }

    /// Where a kept section's files lie.
    fn files_dir(&self, name: &str) -> PathBuf {
        self.out.join(KEPT_DIR).join(format!("{name}.files"))
    }

    /// Section `name`, which reads the inputs `uses`: read back (with its files) when kept
    /// under its key, else measured by `measure` and kept. A kept section that cannot be
    /// read back, or was measured on other inputs, is measured again; a section that cannot
    /// be kept is still reported. Neither fails the report.
    pub fn section<T: Serialize + DeserializeOwned>(&mut self, name: &str, uses: &[&str], commands: &mut Vec<String>, measure: impl FnOnce(&mut Extras) -> Result<T>) -> Result<T> {
        let key = self.key(&self.inputs, uses);
        let file = self.entry_file(name);
        if !self.fresh && file.is_file() {
            match self.read_back::<T>(name, &file) {
                Ok(entry) if entry.key == key => {
                    eprintln!("[{name}] kept from an earlier run of this build on these inputs ({})", file.display());
                    commands.extend(entry.extras.commands);
                    self.reused.push(name.to_string());
                    return Ok(entry.result);
                }
                Ok(entry) => eprintln!("[{name}] {} was measured with {}: measuring again", file.display(), entry.key.differs(&key)),
                Err(e) => eprintln!("[{name}] {} cannot be read back ({e:#}): measuring again", file.display()),
            }
        }
        let mut extras = Extras::default();
        let result = measure(&mut extras)?;
        let entry = Entry { key, extras, result: &result };
        if let Err(e) = self.keep(name, &file, &entry) {
            eprintln!("[{name}] not kept for a rerun: {e:#}");
        }
        commands.extend(entry.extras.commands);
        Ok(result)
    }

    /// The kept entry, its files copied back into the report folder.
    fn read_back<T: DeserializeOwned>(&self, name: &str, file: &Path) -> Result<Entry<T>> {
        let entry: Entry<T> = serde_json::from_slice(&std::fs::read(file)?)?;
        for f in &entry.extras.files {
            let kept = self.files_dir(name).join(f);
            std::fs::copy(&kept, self.out.join(f)).with_context(|| format!("its file {}", kept.display()))?;
        }
        Ok(entry)
    }

    fn keep<T: Serialize>(&self, name: &str, file: &Path, entry: &Entry<&T>) -> Result<()> {
        let now = self.key(&(self.inputs_now)()?, &entry.key.inputs.keys().map(String::as_str).collect::<Vec<_>>());
        anyhow::ensure!(now == entry.key, "its inputs changed while it was measured ({})", entry.key.differs(&now));
        let dir = self.files_dir(name);
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        for f in &entry.extras.files {
            std::fs::copy(self.out.join(f), dir.join(f)).with_context(|| format!("cannot copy {f} into {}", dir.display()))?;
        }
        // Written whole, then renamed: a run killed while writing leaves the old file or none.
        let tmp = file.with_extension("json.part");
        std::fs::write(&tmp, serde_json::to_vec_pretty(entry)?).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, file).with_context(|| format!("cannot write {}", file.display()))?;
        Ok(())
    }
}

/// SHA-256 of the running executable.
pub fn build_sha256() -> Result<String> {
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    dw_pipeline::file_sha256(&exe)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::RefCell;

    /// Inputs the tests change between runs.
    type World = RefCell<BTreeMap<String, String>>;

    fn world(w: &str, args: &str) -> World {
        let m = [("world", w), ("variant/a", "va"), ("gpt2", "g"), ("world clips", args)];
        RefCell::new(m.into_iter().map(|(k, v)| (k.to_string(), v.to_string())).collect())
    }

    fn kept<'a>(dir: &Path, inputs: &'a World, fresh: bool) -> Kept<'a> {
        Kept::new(dir, "b".into(), Box::new(move || Ok(inputs.borrow().clone())), fresh).unwrap()
    }

    /// Measures section `world` (reading the world model, its clips and the variants) with
    /// value `v`, writing `world.png`, and counts how often it measured.
    fn get(k: &mut Kept, v: f64, measured: &mut usize) -> f64 {
        let mut commands = Vec::new();
        let out = k.out.clone();
        let r = k
            .section("world", &["world", "world clips", "variant"], &mut commands, |x| {
                *measured += 1;
                x.commands.push("eval world".into());
                std::fs::write(out.join("world.png"), format!("{v}")).unwrap();
                x.files.push("world.png".into());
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
        let w1 = world("w1", "10");
        assert_eq!(get(&mut kept(d, &w1, false), 1.0, &mut n), 1.0);
        // Same key: read back, not measured, with its file.
        std::fs::remove_file(d.join("world.png")).unwrap();
        let mut k = kept(d, &w1, false);
        assert_eq!((get(&mut k, 2.0, &mut n), n, k.reused.clone()), (1.0, 1, vec!["world".to_string()]));
        assert_eq!(std::fs::read_to_string(d.join("world.png")).unwrap(), "1");
        let used = k.key(&k.inputs, &["world", "world clips", "variant"]);
        assert_eq!(used.inputs.keys().collect::<Vec<_>>(), ["variant/a", "world", "world clips"], "only what it reads");
        // Inputs it does not read change nothing.
        w1.borrow_mut().insert("gpt2".into(), "g2".into());
        assert_eq!((get(&mut kept(d, &w1, false), 2.0, &mut n), n), (1.0, 1));
        // Other arguments, other weights, --fresh: measured again (and kept in its place).
        let w2 = world("w1", "30");
        assert_eq!((get(&mut kept(d, &w2, false), 3.0, &mut n), n), (3.0, 2));
        let w3 = world("w2", "30");
        assert_eq!(kept(d, &w2, false).key(&w2.borrow(), &["world"]).differs(&kept(d, &w3, false).key(&w3.borrow(), &["world"])), "another world");
        assert_eq!((get(&mut kept(d, &w3, false), 4.0, &mut n), n), (4.0, 3));
        assert_eq!((get(&mut kept(d, &w3, true), 5.0, &mut n), n), (5.0, 4));
        assert_eq!((get(&mut kept(d, &w3, false), 6.0, &mut n), n), (5.0, 4));
    }

    #[test]
    fn a_section_whose_inputs_changed_while_it_ran_is_not_kept() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let (mut n, w) = (0, world("w1", "10"));
        let mut k = kept(d, &w, false);
        let mut commands = Vec::new();
        let r = k.section("world", &["world"], &mut commands, |_| {
            n += 1;
            w.borrow_mut().insert("world".into(), "w2".into());
            Ok(1.0)
        });
        assert_eq!(r.unwrap(), 1.0, "still reported");
        assert!(!d.join(KEPT_DIR).join("world.json").exists());
    }

    #[test]
    fn an_unreadable_kept_section_is_measured_again() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let (mut n, w) = (0, world("w1", "10"));
        get(&mut kept(d, &w, false), 1.0, &mut n);
        let file = d.join(KEPT_DIR).join("world.json");
        let text = std::fs::read_to_string(&file).unwrap();
        std::fs::write(&file, &text[..text.len() / 2]).unwrap();
        assert_eq!((get(&mut kept(d, &w, false), 2.0, &mut n), n), (2.0, 2));
        // A result of another shape (an older report's) is measured again too.
        let text = std::fs::read_to_string(&file).unwrap();
        std::fs::write(&file, text.replace("\"result\": 2.0", "\"result\": \"two\"")).unwrap();
        assert_eq!((get(&mut kept(d, &w, false), 3.0, &mut n), n), (3.0, 3));
        // So is one whose files are gone.
        std::fs::remove_dir_all(d.join(KEPT_DIR).join("world.files")).unwrap();
        assert_eq!((get(&mut kept(d, &w, false), 4.0, &mut n), n), (4.0, 4));
        // A section that cannot be kept is still reported.
        std::fs::remove_dir_all(d.join(KEPT_DIR)).unwrap();
        let mut k = kept(d, &w, false);
        std::fs::write(d.join(KEPT_DIR).join("world.files"), "not a folder").unwrap();
        assert_eq!((get(&mut k, 5.0, &mut n), n), (5.0, 5));
        assert!(!file.exists());
    }
}
