//! Wavefront OBJ + MTL with texture atlases, the form StyleCity's released samples take (one
//! OBJ, one PNG atlas, and optionally `seg_texture_index.png`, a semantic label texture).

use crate::error::{Error, Result};
use crate::mesh::{self, TriangleMesh};
use crate::paths;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A face corner: vertex, texture-coordinate and normal indices (0-based).
type Corner = [Option<usize>; 3];

/// The semantic texture StyleCity ships beside its OBJ samples.
pub const SEMANTIC_TEXTURE: &str = "seg_texture_index.png";

#[derive(Debug, Clone, PartialEq)]
pub struct ObjMaterial {
    pub name: String,
    /// Index into [`ObjScene::textures`] of its `map_Kd`.
    pub texture: Option<usize>,
}

/// An OBJ file with its materials, read whole.
pub struct ObjScene {
    root: PathBuf,
    /// The OBJ file and its MTL libraries, below `root`.
    pub obj: String,
    pub mtllibs: Vec<String>,
    pub materials: Vec<ObjMaterial>,
    /// Diffuse texture files below `root`, in first-use order.
    pub textures: Vec<String>,
    /// One mesh per material group; UVs are flipped to glTF's top-left origin.
    pub meshes: Vec<TriangleMesh>,
    /// `seg_texture_index.png` next to the OBJ, when there is one.
    pub semantic_texture: Option<String>,
}

fn floats<const N: usize>(rest: &[&str], min: usize, what: &str) -> Result<[f32; N]> {
    let mut out = [0.0; N];
    if rest.len() < min {
        return Err(Error::malformed(
            what,
            format!("needs at least {min} numbers"),
        ));
    }
    for (o, s) in out.iter_mut().zip(rest) {
        *o = s
            .parse()
            .map_err(|_| Error::malformed(what, format!("{s:?} is not a number")))?;
    }
    Ok(out)
}

/// The rest of a directive's line, which for file names may contain spaces.
fn rest_of<'a>(line: &'a str, key: &str) -> &'a str {
    line.trim_start()[key.len()..].trim()
}

impl ObjScene {
    pub fn open(path: &Path) -> Result<Self> {
        let root = path.parent().unwrap_or(Path::new("")).to_path_buf();
        let obj = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let text = String::from_utf8_lossy(&paths::read(path)?).into_owned();
        let mut scene = ObjScene {
            semantic_texture: root
                .join(SEMANTIC_TEXTURE)
                .is_file()
                .then(|| SEMANTIC_TEXTURE.to_string()),
            root,
            obj,
            mtllibs: Vec::new(),
            materials: Vec::new(),
            textures: Vec::new(),
            meshes: Vec::new(),
        };
        scene.parse(&text)?;
        Ok(scene)
    }

    fn parse_mtl(&mut self, rel: &str) -> Result<()> {
        let text =
            String::from_utf8_lossy(&paths::read(&paths::join(&self.root, rel))?).into_owned();
        for (n, line) in text.lines().enumerate() {
            let what = format!("{rel}:{}", n + 1);
            let mut words = line.split_whitespace();
            match words.next() {
                Some("newmtl") => self.materials.push(ObjMaterial {
                    name: rest_of(line, "newmtl").to_string(),
                    texture: None,
                }),
                Some("map_Kd") => {
                    let arg = rest_of(line, "map_Kd");
                    // Options such as `-s 1 1 1` come first; then the file name is the last word.
                    let file = if arg.starts_with('-') {
                        arg.split_whitespace().last().unwrap_or("")
                    } else {
                        arg
                    };
                    let tex = paths::resolve(rel, file, &what)?;
                    let idx = match self.textures.iter().position(|t| *t == tex) {
                        Some(i) => i,
                        None => {
                            self.textures.push(tex);
                            self.textures.len() - 1
                        }
                    };
                    let m = self
                        .materials
                        .last_mut()
                        .ok_or_else(|| Error::malformed(&what, "map_Kd before any newmtl"))?;
                    m.texture = Some(idx);
                }
                _ => {}
            }
        }
        Ok(())
    }

    fn parse(&mut self, text: &str) -> Result<()> {
        let mut v: Vec<[f32; 3]> = Vec::new();
        let mut vt: Vec<[f32; 2]> = Vec::new();
        let mut vn: Vec<[f32; 3]> = Vec::new();
        // Faces per material, as (v, vt, vn) corner triples.
        let mut groups: Vec<(Option<usize>, Vec<Corner>)> = Vec::new();
        let mut current: Option<usize> = None;
        let mut current_group: Option<usize> = None;
        for (n, line) in text.lines().enumerate() {
            let what = format!("{}:{}", self.obj, n + 1);
            let words: Vec<&str> = line.split_whitespace().collect();
            let Some((&key, rest)) = words.split_first() else {
                continue;
            };
            match key {
                "v" => v.push(floats::<3>(rest, 3, &what)?),
                "vt" => vt.push(floats::<2>(rest, 1, &what)?),
                "vn" => vn.push(floats::<3>(rest, 3, &what)?),
                "mtllib" => {
                    let rel = paths::resolve(&self.obj, rest_of(line, "mtllib"), &what)?;
                    self.parse_mtl(&rel)?;
                    self.mtllibs.push(rel);
                }
                "usemtl" => {
                    let name = rest_of(line, "usemtl");
                    current = self.materials.iter().position(|m| m.name == name);
                    current_group = None;
                }
                "f" => {
                    if rest.len() < 3 {
                        return Err(Error::malformed(&what, "a face needs at least 3 corners"));
                    }
                    let mut corners = Vec::with_capacity(rest.len());
                    for c in rest {
                        let mut parts = c.split('/');
                        let mut idx = |len: usize, required: bool| -> Result<Option<usize>> {
                            let s = parts.next().unwrap_or("");
                            if s.is_empty() {
                                return if required {
                                    Err(Error::malformed(
                                        &what,
                                        format!("corner {c:?} has no vertex index"),
                                    ))
                                } else {
                                    Ok(None)
                                };
                            }
                            let i: i64 = s.parse().map_err(|_| {
                                Error::malformed(&what, format!("{s:?} is not an index"))
                            })?;
                            // Negative indices count back from the latest element.
                            let abs = if i < 0 { len as i64 + i } else { i - 1 };
                            if abs < 0 || abs >= len as i64 {
                                return Err(Error::malformed(
                                    &what,
                                    format!("index {i} is out of range of {len}"),
                                ));
                            }
                            Ok(Some(abs as usize))
                        };
                        corners.push([
                            idx(v.len(), true)?,
                            idx(vt.len(), false)?,
                            idx(vn.len(), false)?,
                        ]);
                    }
                    let g = match current_group {
                        Some(g) => g,
                        None => {
                            groups.push((current, Vec::new()));
                            groups.len() - 1
                        }
                    };
                    current_group = Some(g);
                    // Polygons become fans, as OBJ faces are convex by convention.
                    for i in 1..corners.len() - 1 {
                        groups[g].1.extend([corners[0], corners[i], corners[i + 1]]);
                    }
                }
                _ => {}
            }
        }
        for (material, corners) in groups {
            if corners.is_empty() {
                continue;
            }
            let mut map: HashMap<Corner, u32> = HashMap::new();
            let has_uv = corners.iter().all(|c| c[1].is_some());
            let has_n = corners.iter().all(|c| c[2].is_some());
            let mut m = TriangleMesh {
                name: material.map(|i| self.materials[i].name.clone()),
                transform: mesh::IDENTITY,
                positions: Vec::new(),
                normals: has_n.then(Vec::new),
                uvs: has_uv.then(Vec::new),
                indices: Vec::with_capacity(corners.len()),
                material,
                base_color_image: material.and_then(|i| self.materials[i].texture),
            };
            for c in corners {
                let next = m.positions.len() as u32;
                let idx = *map.entry(c).or_insert(next);
                if idx == next {
                    m.positions.push(c[0].map_or([0.0; 3], |i| v[i]));
                    if let (Some(uv), Some(t)) = (&mut m.uvs, c[1]) {
                        uv.push([vt[t][0], 1.0 - vt[t][1]]);
                    }
                    if let (Some(nm), Some(t)) = (&mut m.normals, c[2]) {
                        nm.push(vn[t]);
                    }
                }
                m.indices.push(idx);
            }
            self.meshes.push(m);
        }
        Ok(())
    }

    pub fn root_dir(&self) -> &Path {
        &self.root
    }

    pub fn texture_bytes(&self, i: usize) -> Result<Vec<u8>> {
        let rel = self
            .textures
            .get(i)
            .ok_or_else(|| Error::malformed(&self.obj, format!("texture {i} does not exist")))?;
        // A bare "No such file" names neither the material nor the library that want it.
        paths::read_named(&paths::join(&self.root, rel), &self.obj, || {
            let users: Vec<&str> = (self.materials.iter())
                .filter(|m| m.texture == Some(i))
                .map(|m| m.name.as_str())
                .collect();
            let users = match users.is_empty() {
                true => "no material".to_string(),
                false => format!("material {}", users.join(", ")),
            };
            format!(
                "the map_Kd {rel:?} of {users} (in {})",
                self.mtllibs.join(", ")
            )
        })
    }

    pub fn decode_texture(&self, i: usize) -> Result<image::RgbaImage> {
        let what = self.textures.get(i).cloned().unwrap_or_default();
        crate::gltf::decode_image(&self.texture_bytes(i)?, &what)
    }
}
