//! [`ParamGroup`]: a named set of trainable variables (one per network or per
//! optimizer), its seeded initialisation, and atomic safetensors save/load.
//!
//! A group wraps a candle [`VarMap`]. Layers are built from [`ParamGroup::vb`]
//! like from any `VarBuilder`; missing variables are created on first use.
//!
//! **Seeded initialisation.** candle's own random init is not seedable, so the
//! group's backend draws every random initial value (`Init::Randn`,
//! `Init::Uniform`, and candle's default `Init::Kaiming` as candle defines it)
//! from a ChaCha8 generator seeded with
//! `mix(group seed, FNV-1a(full parameter name))`. The values of a parameter
//! therefore depend only on the group seed and its name, not on the order in
//! which layers are built. [`crate::init`] builds orthogonal matrices from
//! these seeded Gaussians, so a whole network is reproducible from one seed.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::{NnError, Result};

/// A named group of trainable variables with a seed for their initialisation.
///
/// Cloning a group is cheap and yields a handle to the same variables.
#[derive(Clone)]
pub struct ParamGroup {
    varmap: VarMap,
    seed: u64,
    dtype: DType,
    device: Device,
}

impl std::fmt::Debug for ParamGroup {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ParamGroup")
            .field("seed", &self.seed)
            .field("dtype", &self.dtype)
            .field("device", &self.device)
            .field("names", &self.names())
            .finish()
    }
}

/// 64-bit FNV-1a hash of a string: stable across platforms and Rust versions.
fn fnv1a(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.as_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// SplitMix64 finaliser, used to mix the group seed with a name hash.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The generator used for the initial values of parameter `name` in a group with `seed`.
pub fn param_rng(seed: u64, name: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix(seed ^ splitmix(fnv1a(name))))
}

/// The `VarBuilder` backend of a [`ParamGroup`]: a `VarMap` whose random
/// initialisations are seeded per parameter name.
struct SeededBackend {
    varmap: VarMap,
    seed: u64,
}

impl SeededBackend {
    fn make(
        &self,
        shape: &Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let n = shape.elem_count();
        let mut rng = param_rng(self.seed, name);
        let values: Vec<f64> = match init {
            Init::Const(c) => return Tensor::full(c, shape, dev)?.to_dtype(dtype),
            Init::Randn { mean, stdev } => (0..n)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    mean + stdev * z
                })
                .collect(),
            Init::Uniform { lo, up } => (0..n).map(|_| rng.gen_range(lo..up)).collect(),
            // candle's default hint for `linear` and `conv2d` weights, drawn
            // here as candle defines it (std = gain / √fan) but from the seeded
            // stream, so layers built with candle_nn's helpers are reproducible
            Init::Kaiming {
                dist,
                fan,
                non_linearity,
            } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    candle_nn::init::NormalOrUniform::Uniform => {
                        let bound = 3f64.sqrt() * std;
                        (0..n)
                            .map(|_| {
                                if bound > 0.0 {
                                    rng.gen_range(-bound..bound)
                                } else {
                                    0.0
                                }
                            })
                            .collect()
                    }
                    candle_nn::init::NormalOrUniform::Normal => (0..n)
                        .map(|_| {
                            let z: f64 = StandardNormal.sample(&mut rng);
                            std * z
                        })
                        .collect(),
                }
            }
        };
        Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)
    }
}

impl candle_nn::var_builder::SimpleBackend for SeededBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned VarMap lock".into()))?;
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!(
                    "shape mismatch on {name}: requested {s:?}, stored {:?}",
                    var.shape()
                )
            }
            return Ok(var.as_tensor().clone());
        }
        let init = self.make(&s, name, h, dtype, dev)?;
        let var = Var::from_tensor(&init)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned VarMap lock".into()))?;
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("cannot find {name} in ParamGroup"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

impl ParamGroup {
    /// An empty f32 group whose random initial values derive from `seed`.
    pub fn new(seed: u64, device: &Device) -> Self {
        Self::with_dtype(seed, DType::F32, device)
    }

    /// An empty group of the given dtype (f64 for gradient checks).
    pub fn with_dtype(seed: u64, dtype: DType, device: &Device) -> Self {
        Self {
            varmap: VarMap::new(),
            seed,
            dtype,
            device: device.clone(),
        }
    }

    /// A `VarBuilder` over this group: layers built from it create (seeded) or
    /// reuse the group's variables.
    pub fn vb(&self) -> VarBuilder<'static> {
        let backend = SeededBackend {
            varmap: self.varmap.clone(),
            seed: self.seed,
        };
        VarBuilder::from_backend(Box::new(backend), self.dtype, self.device.clone())
    }

    /// The seed of this group's initialisation.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The dtype of variables created through [`ParamGroup::vb`].
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device of this group.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The underlying candle `VarMap` (shared, not a copy).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Parameter names in sorted (stable) order.
    pub fn names(&self) -> Vec<String> {
        self.named_vars().into_iter().map(|(n, _)| n).collect()
    }

    /// `(name, var)` pairs in sorted name order.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = match self.varmap.data().lock() {
            Ok(d) => d,
            Err(p) => p.into_inner(),
        };
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The variables in sorted name order (for an optimizer or `GradStore` lookups).
    pub fn vars(&self) -> Vec<Var> {
        self.named_vars().into_iter().map(|(_, v)| v).collect()
    }

    /// The variable called `name`, if any.
    pub fn get(&self, name: &str) -> Option<Var> {
        let data = match self.varmap.data().lock() {
            Ok(d) => d,
            Err(p) => p.into_inner(),
        };
        data.get(name).cloned()
    }

    /// Number of variables.
    pub fn len(&self) -> usize {
        self.named_vars().len()
    }

    /// Whether the group holds no variables yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total number of scalar parameters.
    pub fn num_params(&self) -> usize {
        self.named_vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// Current values as a name → tensor map (copies, detached from the variables).
    pub fn to_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (name, var) in self.named_vars() {
            out.insert(name, var.as_tensor().detach().copy()?);
        }
        Ok(out)
    }

    /// Overwrite every variable from `tensors`, which must hold exactly this
    /// group's names with the same shapes (error naming the culprits otherwise).
    /// Values are converted to the variable's dtype and device.
    pub fn set_from_tensors(&self, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
        let vars = self.named_vars();
        check_names(
            vars.iter().map(|(n, _)| n.as_str()),
            tensors.keys().map(String::as_str),
        )?;
        for (name, var) in &vars {
            let t = &tensors[name];
            if t.dims() != var.dims() {
                return Err(NnError::ParamShape {
                    name: name.clone(),
                    expected: var.dims().to_vec(),
                    got: t.dims().to_vec(),
                });
            }
        }
        for (name, var) in &vars {
            let t = tensors[name]
                .to_dtype(var.dtype())?
                .to_device(var.device())?;
            var.set(&t)?;
        }
        Ok(())
    }

    /// Hard copy: set every variable of `self` to the value of the same-named
    /// variable of `other` (names and shapes must match exactly).
    pub fn copy_from(&self, other: &ParamGroup) -> Result<()> {
        self.set_from_tensors(&other.to_tensors()?)
    }

    /// Save all variables to a safetensors file, atomically: the data go to a
    /// temporary file next to `path`, which is then renamed over `path`.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let map: HashMap<String, Tensor> = self.to_tensors()?.into_iter().collect();
        save_tensors_atomic(&map, path.as_ref())
    }

    /// Load all variables from a safetensors file written by [`ParamGroup::save`].
    /// The file must hold exactly this group's names with the same shapes.
    /// Build the model first (so the variables exist), then load.
    pub fn load(&self, path: impl AsRef<Path>) -> Result<()> {
        let map = load_tensors(path.as_ref(), &self.device)?;
        self.set_from_tensors(&map)
    }
}

/// Error unless the two name sets are equal; lists what is missing / extra.
pub(crate) fn check_names<'a>(
    expected: impl Iterator<Item = &'a str>,
    got: impl Iterator<Item = &'a str>,
) -> Result<()> {
    let e: std::collections::BTreeSet<&str> = expected.collect();
    let g: std::collections::BTreeSet<&str> = got.collect();
    if e == g {
        return Ok(());
    }
    Err(NnError::NameMismatch {
        missing: e.difference(&g).map(|s| s.to_string()).collect(),
        unexpected: g.difference(&e).map(|s| s.to_string()).collect(),
    })
}

/// Write named tensors to `path` as safetensors via a temporary file and a rename.
pub fn save_tensors_atomic(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let file_name = path
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "params".to_string());
    let tmp = path.with_file_name(format!(".{file_name}.tmp-{}", std::process::id()));
    if let Err(e) = candle_core::safetensors::save(tensors, &tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.into());
    }
    std::fs::rename(&tmp, path).map_err(|source| {
        let _ = std::fs::remove_file(&tmp);
        NnError::Io {
            path: path.to_path_buf(),
            source,
        }
    })
}

/// Read every tensor of a safetensors file onto `device`.
pub fn load_tensors(path: &Path, device: &Device) -> Result<BTreeMap<String, Tensor>> {
    if !path.exists() {
        return Err(NnError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "file not found"),
        });
    }
    let map = candle_core::safetensors::load(path, device)?;
    Ok(map.into_iter().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candles_kaiming_default_is_seeded_with_candles_scale() {
        let weights = |seed: u64| {
            let g = ParamGroup::new(seed, &Device::Cpu);
            // candle_nn::linear: Kaiming-normal weights (fan in, ReLU gain)
            candle_nn::linear(200, 300, g.vb().pp("fc"))
                .unwrap()
                .weight()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let (a, b, c) = (weights(3), weights(3), weights(4));
        assert_eq!(a, b);
        assert_ne!(a, c);
        let n = a.len() as f64;
        let std = (a.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n).sqrt();
        let want = 2f64.sqrt() / 200f64.sqrt();
        assert!((std / want - 1.0).abs() < 0.02, "std {std}, want {want}");
        // uniform Kaiming stays inside its bound and fills it
        let g = ParamGroup::new(1, &Device::Cpu);
        let u = g
            .vb()
            .get_with_hints((50, 40), "u", candle_nn::init::DEFAULT_KAIMING_UNIFORM)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let bound = 3f64.sqrt() * 2f64.sqrt() / 40f64.sqrt();
        assert!(u.iter().all(|&v| (v as f64).abs() <= bound));
        assert!(u.iter().any(|&v| (v as f64).abs() > 0.9 * bound));
    }

    fn model(g: &ParamGroup) {
        crate::init::orthogonal(&g.vb().pp("net"), 4, 3, "weight", 1.0).unwrap();
        crate::init::zeros(&g.vb().pp("net"), &[4], "bias").unwrap();
        crate::init::constant(&g.vb(), &[1], "alpha", 0.5).unwrap();
    }

    #[test]
    fn names_are_sorted_and_counted() {
        let g = ParamGroup::new(0, &Device::Cpu);
        model(&g);
        assert_eq!(g.names(), vec!["alpha", "net.bias", "net.weight"]);
        assert_eq!(g.num_params(), 17);
        assert_eq!(g.len(), 3);
    }

    #[test]
    fn save_load_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        let a = ParamGroup::new(1, &Device::Cpu);
        model(&a);
        a.save(&path).unwrap();
        // Only the final file is left behind.
        let files: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(files.len(), 1);
        let b = ParamGroup::new(2, &Device::Cpu);
        model(&b);
        assert_ne!(
            a.to_tensors().unwrap()["net.weight"]
                .to_vec2::<f32>()
                .unwrap(),
            b.to_tensors().unwrap()["net.weight"]
                .to_vec2::<f32>()
                .unwrap()
        );
        b.load(&path).unwrap();
        assert_eq!(
            a.to_tensors().unwrap()["net.weight"]
                .to_vec2::<f32>()
                .unwrap(),
            b.to_tensors().unwrap()["net.weight"]
                .to_vec2::<f32>()
                .unwrap()
        );

        // Extra parameter in the receiver: the file misses it.
        let c = ParamGroup::new(3, &Device::Cpu);
        model(&c);
        crate::init::zeros(&c.vb(), &[2], "extra").unwrap();
        let e = c.load(&path).unwrap_err().to_string();
        assert!(e.contains("extra"), "{e}");
        // Mis-shaped parameter.
        let d = ParamGroup::new(3, &Device::Cpu);
        crate::init::orthogonal(&d.vb().pp("net"), 5, 3, "weight", 1.0).unwrap();
        crate::init::zeros(&d.vb().pp("net"), &[4], "bias").unwrap();
        crate::init::constant(&d.vb(), &[1], "alpha", 0.5).unwrap();
        let e = d.load(&path).unwrap_err();
        assert!(
            matches!(e, NnError::ParamShape { ref name, .. } if name == "net.weight"),
            "{e}"
        );
        // Missing file.
        assert!(matches!(
            a.load(dir.path().join("nope")),
            Err(NnError::Io { .. })
        ));
    }

    #[test]
    fn copy_from_makes_equal_and_clone_shares() {
        let a = ParamGroup::new(1, &Device::Cpu);
        model(&a);
        let b = ParamGroup::new(9, &Device::Cpu);
        model(&b);
        b.copy_from(&a).unwrap();
        assert_eq!(
            a.to_tensors().unwrap()["net.weight"]
                .to_vec2::<f32>()
                .unwrap(),
            b.to_tensors().unwrap()["net.weight"]
                .to_vec2::<f32>()
                .unwrap()
        );
        let shared = a.clone();
        shared
            .get("alpha")
            .unwrap()
            .set(&Tensor::new(&[2f32], &Device::Cpu).unwrap())
            .unwrap();
        assert_eq!(
            a.get("alpha")
                .unwrap()
                .as_tensor()
                .to_vec1::<f32>()
                .unwrap(),
            vec![2.0]
        );
    }
}
