//! The study's scene files (`renderer/scenes/tradeoff/*.toml`): a phantom from the simulator
//! (kind, clean or with speckle, time, seed) plus the renderer scene (TF, camera, light). The
//! volume size and viewport come from the command line so one set of files serves the CI run,
//! the committed run and a bigger machine.

use anyhow::{Context, Result, bail};
use protocol::Volume;
use renderer::Scene;
use serde::Deserialize;
use simulator::phantom::{PhantomKind, PhantomSpec, generate};
use std::path::{Path, PathBuf};

/// Largest scene file accepted (bytes): a scene is a few dozen lines.
pub const MAX_SCENE_FILE_BYTES: u64 = 64 * 1024;

/// One scene of the study.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyScene {
    /// Short name used in tables, file names and the CSV.
    pub name: String,
    /// The server's scene class (a `Scene::builtin` preset name) the frontier is written for.
    pub scene_class: String,
    /// What the scene is for, one line.
    #[serde(default)]
    pub description: String,
    /// Simulator phantom: heart, shell, sphere-plane, marschner-lobb.
    pub phantom: String,
    /// `true`: the realistic phantom (sector, speckle, log compression); `false`: clean.
    #[serde(default)]
    pub speckle: bool,
    /// Time in the cardiac cycle (s).
    #[serde(default)]
    pub time_s: f64,
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// The renderer scene; method, slice distance, subsamples, fidelity, viewport and camera
    /// azimuth are overridden per measurement.
    pub scene: Scene,
}

fn default_seed() -> u64 {
    1
}

impl StudyScene {
    pub fn from_toml_str(text: &str) -> Result<StudyScene> {
        let s: StudyScene = toml::from_str(text)?;
        s.scene.validate()?;
        s.phantom_kind()?;
        if s.name.is_empty()
            || !s
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-')
        {
            bail!(
                "scene name {:?} must be non-empty ASCII letters, digits and '-'",
                s.name
            );
        }
        Ok(s)
    }

    pub fn load(path: &Path) -> Result<StudyScene> {
        let len = std::fs::metadata(path)
            .with_context(|| format!("scene file {}", path.display()))?
            .len();
        if len > MAX_SCENE_FILE_BYTES {
            bail!(
                "scene file {} is {len} bytes, more than {MAX_SCENE_FILE_BYTES}",
                path.display()
            );
        }
        let text = std::fs::read_to_string(path)?;
        StudyScene::from_toml_str(&text).with_context(|| format!("scene file {}", path.display()))
    }

    pub fn phantom_kind(&self) -> Result<PhantomKind> {
        Ok(self.phantom.parse::<PhantomKind>()?)
    }

    /// The phantom volume, `size`³ voxels.
    pub fn volume(&self, size: u32) -> Result<Volume> {
        let kind = self.phantom_kind()?;
        let spec = if self.speckle {
            PhantomSpec::new(kind, [size; 3])
        } else {
            PhantomSpec::clean(kind, [size; 3])
        };
        Ok(generate(&spec, self.time_s, self.seed))
    }
}

/// The scene files of `dir` (sorted by file name), or those named in `names` (a name is a file
/// stem in `dir` or a path).
pub fn load_scenes(dir: &Path, names: &[String]) -> Result<Vec<StudyScene>> {
    let paths: Vec<PathBuf> = if names.is_empty() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("scene directory {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        v.sort();
        v
    } else {
        names
            .iter()
            .map(|n| {
                let p = PathBuf::from(n);
                if p.extension().is_some_and(|x| x == "toml") {
                    p
                } else {
                    dir.join(format!("{n}.toml"))
                }
            })
            .collect()
    };
    if paths.is_empty() {
        bail!("no scene files in {}", dir.display());
    }
    paths.iter().map(|p| StudyScene::load(p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn committed_scenes_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/tradeoff");
        let scenes = load_scenes(&dir, &[]).unwrap();
        assert!(scenes.len() >= 7, "{}", scenes.len());
        let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
        for want in [
            "heart-soft",
            "heart-sharp",
            "marschner-lobb",
            "sphere-plane",
            "heart-chromatic",
            "sphere-plane-key-fill",
        ] {
            assert!(names.contains(&want), "{names:?}");
        }
        let by_name = |n: &str| scenes.iter().find(|s| s.name == n).unwrap();
        assert!(
            by_name("heart-chromatic")
                .scene
                .transfer_function
                .is_chromatic()
        );
        assert_eq!(by_name("sphere-plane-key-fill").scene.lights.len(), 2);
        for s in &scenes {
            assert!(
                Scene::BUILTINS.contains(&s.scene_class.as_str()),
                "{}",
                s.scene_class
            );
        }
    }

    #[test]
    fn bad_scene_names_the_problem() {
        let e = StudyScene::from_toml_str(
            "name = \"x\"\nscene_class = \"heart\"\nphantom = \"teapot\"\n[scene]\n",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("teapot"), "{e:#}");
        let e = StudyScene::from_toml_str(
            "name = \"a b\"\nscene_class = \"heart\"\nphantom = \"shell\"\n[scene]\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("scene name"), "{e}");
    }
}
