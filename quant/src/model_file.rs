//! [`ModelFile`]: an opened `.safetensors` or `.pth`, its tensors ready for the core.
//!
//! Safetensors tensors are borrowed from a memory map where they are aligned for their dtype
//! (our writer aligns every tensor). A `.pth` zip usually stores its storages uncompressed and
//! 64-byte aligned, so those are borrowed from the map too; deflated or misaligned data is
//! copied once into 8-byte-aligned buffers. BF16 is widened to F32 once at load (the core has
//! no bf16 kernels); F16 stays F16.

use crate::error::{Problem, QuantError};
use crate::header;
use crate::pickle::{self, PickledTensor, TorchDtype};
use half::{bf16, f16};
use ivggt_core::weights::{DType, TensorRef, WeightSource};
use ivggt_core::ModelConfig;
use memmap2::Mmap;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Cursor, Read};
use std::path::{Path, PathBuf};

/// The container a [`ModelFile`] was read from (found by content, not by extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Safetensors,
    /// `torch.save` zip: `*/data.pkl` plus `*/data/N` storages.
    Pth,
}

/// One tensor as the core will see it.
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a> {
    pub name: &'a str,
    pub dtype: DType,
    /// The dtype in the file (BF16 tensors are `F32` here).
    pub stored_dtype: &'static str,
    pub shape: &'a [usize],
    pub bytes: &'a [u8],
}

#[derive(Debug, Clone, Copy)]
enum Loc {
    /// A byte range of the memory-mapped file.
    Map { start: usize, end: usize },
    /// A byte range of `owned[buf]`.
    Own { buf: usize, start: usize, end: usize },
}

#[derive(Debug)]
struct Entry {
    name: String,
    dtype: DType,
    stored: &'static str,
    shape: Vec<usize>,
    loc: Loc,
}

/// An opened model file.
///
/// It is a [`WeightSource`] through a shared reference, so the core's `Loader` can bind from it:
/// ```no_run
/// # use ivggt_quant::ModelFile;
/// let file = ModelFile::open("model.safetensors".as_ref())?;
/// let src = &file; // `&ModelFile` implements `WeightSource<'_>`
/// let model = ivggt_core::model::StreamVggt::load(file.config(), &src);
/// let bound = ivggt_core::weights::Bound::default();
/// let loader = ivggt_core::weights::Loader::new(&src, &bound);
/// # Ok::<(), ivggt_quant::QuantError>(())
/// ```
pub struct ModelFile {
    path: PathBuf,
    format: Format,
    map: Option<Mmap>,
    /// Copies (decompressed, realigned or widened tensors), `u64` for 8-byte alignment.
    owned: Vec<Vec<u64>>,
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
    metadata: BTreeMap<String, String>,
    config: ModelConfig,
    config_from_file: bool,
    notes: Vec<String>,
    skipped: usize,
    /// Zip entries borrowed without reading them, whose CRC [`ModelFile::verify`] checks.
    unchecked: Vec<Unchecked>,
}

#[derive(Debug)]
struct Unchecked {
    entry: String,
    start: usize,
    end: usize,
    crc32: u32,
}

impl std::fmt::Debug for ModelFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelFile")
            .field("path", &self.path)
            .field("format", &self.format)
            .field("tensors", &self.entries.len())
            .finish()
    }
}

const ZIP_MAGIC: &[u8] = b"PK\x03\x04";

impl ModelFile {
    /// Opens a `.safetensors` or `.pth` file, telling them apart by their first bytes.
    pub fn open(path: &Path) -> Result<ModelFile, QuantError> {
        let err = |m: String| QuantError::format(path, m);
        let file = File::open(path).map_err(|e| QuantError::io(path, "open the file", e))?;
        let len = file.metadata().map_err(|e| QuantError::io(path, "read the file's size", e))?.len();
        if len == 0 {
            return Err(err("file is empty".into()));
        }
        // SAFETY: the map is read-only. Like every memory-mapped loader, this relies on the file
        // not being truncated or rewritten by another process while it is open; our own writer
        // never rewrites a file in place (it renames a new one over it).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| QuantError::io(path, "memory-map the file", e))?;
        let mut mf = ModelFile {
            path: path.to_path_buf(),
            format: Format::Safetensors,
            map: None,
            owned: Vec::new(),
            entries: Vec::new(),
            index: HashMap::new(),
            metadata: BTreeMap::new(),
            config: ModelConfig::PUBLISHED,
            config_from_file: false,
            notes: Vec::new(),
            skipped: 0,
            unchecked: Vec::new(),
        };
        if map.starts_with(ZIP_MAGIC) {
            mf.format = Format::Pth;
            mf.load_pth(&map)?;
        } else if map.len() >= 2 && map[0] == 0x80 && map[1] <= 5 {
            return Err(err(
                "a legacy (non-zip) torch.save pickle; re-save it with torch >= 1.6 (the default zip format)".into(),
            ));
        } else if map.len() < 9 || map[8] == b'{' {
            mf.load_safetensors(&map)?;
        } else {
            let head: Vec<String> = map.iter().take(8).map(|b| format!("{b:02x}")).collect();
            return Err(err(format!(
                "neither a safetensors file nor a PyTorch zip checkpoint (starts with {})",
                head.join(" ")
            )));
        }
        mf.map = Some(map);
        mf.finish()?;
        Ok(mf)
    }

    fn qerr(&self, m: String) -> QuantError {
        QuantError::format(&self.path, m)
    }

    fn load_safetensors(&mut self, map: &[u8]) -> Result<(), QuantError> {
        let h = header::parse(map).map_err(|p| QuantError::new(&self.path, p))?;
        let mut widened = 0usize;
        let mut copied = 0usize;
        for t in h.tensors {
            if unused(&t.name) {
                self.skipped += 1;
                continue;
            }
            let start = h.data_start + t.start;
            let end = h.data_start + t.end;
            let bytes = &map[start..end];
            let (dtype, loc, stored) = match t.dtype {
                DType::BF16 => {
                    widened += 1;
                    (DType::F32, self.own(widen_bf16(bytes)), "BF16")
                }
                d if start % d.size() != 0 => {
                    copied += 1;
                    (d, self.own(copy_aligned(bytes)), d.as_str())
                }
                d => (d, Loc::Map { start, end }, d.as_str()),
            };
            self.entries.push(Entry { name: t.name, dtype, stored, shape: t.shape, loc });
        }
        if widened > 0 {
            self.notes.push(format!("widened {widened} BF16 tensors to F32 at load"));
        }
        if copied > 0 {
            self.notes.push(format!("copied {copied} tensors not aligned for their dtype"));
        }
        self.metadata = h.metadata;
        Ok(())
    }

    fn own(&mut self, buf: (Vec<u64>, usize)) -> Loc {
        self.owned.push(buf.0);
        Loc::Own { buf: self.owned.len() - 1, start: 0, end: buf.1 }
    }

    fn load_pth(&mut self, map: &[u8]) -> Result<(), QuantError> {
        let path = self.path.clone();
        let zerr = |m: String| QuantError::format(&path, m);
        let mut zip = zip::ZipArchive::new(Cursor::new(map))
            .map_err(|e| zerr(format!("not a readable zip archive (truncated?): {e}")))?;
        // torch writes `<archive name>/data.pkl`; the archive name is the file's stem at save time.
        let pkls: Vec<String> = zip
            .file_names()
            .filter(|n| *n == "data.pkl" || (n.ends_with("/data.pkl") && n.matches('/').count() == 1))
            .map(str::to_string)
            .collect();
        let pkl_name = match pkls.as_slice() {
            [one] => one.clone(),
            [] => return Err(zerr("zip has no `data.pkl`: not a torch.save checkpoint".into())),
            _ => return Err(zerr(format!("zip has several pickles ({}): ambiguous checkpoint", pkls.join(", ")))),
        };
        let prefix = pkl_name.strip_suffix("data.pkl").unwrap_or("").to_string();
        if let Ok(bo) = read_entry_small(&mut zip, &format!("{prefix}byteorder")) {
            if bo != b"little" {
                return Err(zerr(format!(
                    "checkpoint byte order is `{}`; only little-endian checkpoints are read",
                    String::from_utf8_lossy(&bo)
                )));
            }
        }
        let pkl = read_entry_small(&mut zip, &pkl_name).map_err(|e| zerr(format!("`{pkl_name}`: {e}")))?;
        let sd = pickle::read_state_dict(&pkl).map_err(|m| QuantError::new(&self.path, Problem::Pickle(m)))?;
        self.notes.extend(sd.notes);

        // Storages are read once each, however many tensors view them.
        let mut storages: HashMap<String, (TorchDtype, Storage)> = HashMap::new();
        let mut widened = 0usize;
        let mut copied = 0usize;
        for t in sd.tensors {
            // Before any storage is read: the track head's tensors cost neither memory nor errors.
            if unused(&t.name) {
                self.skipped += 1;
                continue;
            }
            let dtype = match t.storage.dtype {
                TorchDtype::F32 => DType::F32,
                TorchDtype::F16 => DType::F16,
                TorchDtype::BF16 => DType::BF16,
                d => {
                    return Err(QuantError::new(
                        &self.path,
                        Problem::UnsupportedDtype { tensor: t.name, dtype: d.as_str().into() },
                    ))
                }
            };
            if !storages.contains_key(&t.storage.key) {
                let s = self.read_storage(&mut zip, map, &prefix, &t)?;
                storages.insert(t.storage.key.clone(), (t.storage.dtype, s));
            }
            let (sdt, storage) = &storages[&t.storage.key];
            if *sdt != t.storage.dtype {
                return Err(zerr(format!(
                    "storage `{}` is used as both {} and {}",
                    t.storage.key,
                    sdt.as_str(),
                    t.storage.dtype.as_str()
                )));
            }
            let es = dtype.size();
            let nbytes = t.numel() * es; // cannot overflow: checked by the pickle reader
            let (sbytes, sbase): (&[u8], usize) = match *storage {
                Storage::Map { start, end } => (&map[start..end], start),
                Storage::Own(i) => (bytemuck::cast_slice(&self.owned[i]), 0),
            };
            let (loc, stored) = if dtype == DType::BF16 {
                widened += 1;
                let raw = gather(sbytes, &t, es);
                (self.own(widen_bf16(&raw)), "BF16")
            } else if !t.is_contiguous() {
                copied += 1;
                let raw = gather(sbytes, &t, es);
                (self.own(copy_aligned(&raw)), dtype.as_str())
            } else {
                let start = t.offset * es;
                let abs = sbase + start;
                match *storage {
                    Storage::Map { .. } if abs % es != 0 => {
                        copied += 1;
                        (self.own(copy_aligned(&sbytes[start..start + nbytes])), dtype.as_str())
                    }
                    Storage::Map { .. } => (Loc::Map { start: abs, end: abs + nbytes }, dtype.as_str()),
                    Storage::Own(buf) => (Loc::Own { buf, start, end: start + nbytes }, dtype.as_str()),
                }
            };
            let dtype = if dtype == DType::BF16 { DType::F32 } else { dtype };
            self.entries.push(Entry { name: t.name, dtype, stored, shape: t.shape, loc });
        }
        if widened > 0 {
            self.notes.push(format!("widened {widened} BF16 tensors to F32 at load"));
        }
        if copied > 0 {
            self.notes.push(format!("copied {copied} strided or unaligned tensors"));
        }
        Ok(())
    }

    fn read_storage(
        &mut self,
        zip: &mut zip::ZipArchive<Cursor<&[u8]>>,
        map: &[u8],
        prefix: &str,
        t: &PickledTensor,
    ) -> Result<Storage, QuantError> {
        let key = &t.storage.key;
        let name = format!("{prefix}data/{key}");
        let expect = t.storage.numel.saturating_mul(t.storage.dtype.size()); // < 2^64: checked by the pickle reader
        let zerr = |m: String| QuantError::format(&self.path, m);
        let mut f = zip.by_name(&name).map_err(|e| {
            zerr(format!("storage `{key}` of tensor `{}`: zip entry `{name}` is unreadable: {e}", t.name))
        })?;
        if f.size() != expect as u64 {
            return Err(zerr(format!(
                "storage `{key}` (zip entry `{name}`) has {} bytes but the pickle says {} {} elements ({expect} bytes)",
                f.size(),
                t.storage.numel,
                t.storage.dtype.as_str()
            )));
        }
        if f.compression() == zip::CompressionMethod::Stored && f.compressed_size() == f.size() {
            let start = usize::try_from(f.data_start()).unwrap_or(usize::MAX);
            if let Some(end) = start.checked_add(expect).filter(|&e| e <= map.len()) {
                self.unchecked.push(Unchecked { entry: name.clone(), start, end, crc32: f.crc32() });
                return Ok(Storage::Map { start, end });
            }
            return Err(zerr(format!("storage `{key}` (zip entry `{name}`) runs past the end of the file")));
        }
        let mut buf = vec![0u64; expect.div_ceil(8)];
        let dst = &mut bytemuck::cast_slice_mut::<u64, u8>(&mut buf)[..expect];
        f.read_exact(dst)
            .map_err(|e| zerr(format!("storage `{key}` (zip entry `{name}`) cannot be decompressed: {e}")))?;
        // Reading to the end makes the zip reader check the CRC.
        let mut rest = Vec::new();
        f.read_to_end(&mut rest).map_err(|e| zerr(format!("storage `{key}` (zip entry `{name}`) is corrupt: {e}")))?;
        if !rest.is_empty() {
            return Err(zerr(format!("storage `{key}` (zip entry `{name}`) is longer than its size")));
        }
        self.owned.push(buf);
        Ok(Storage::Own(self.owned.len() - 1))
    }

    /// Name clean-up shared by both formats, the index, and the configuration.
    fn finish(&mut self) -> Result<(), QuantError> {
        for p in ["module.", "model."] {
            if !self.entries.is_empty() && self.entries.iter().all(|e| e.name.starts_with(p)) {
                for e in &mut self.entries {
                    e.name.drain(..p.len());
                }
                self.notes.push(format!("stripped the `{p}` prefix from every tensor name"));
            }
        }
        if self.skipped > 0 {
            self.notes.push(format!("skipped {} track_head.* tensors: the track head is not used", self.skipped));
        }
        for (i, e) in self.entries.iter().enumerate() {
            if self.index.insert(e.name.clone(), i).is_some() {
                return Err(self.qerr(format!("tensor `{}` appears twice", e.name)));
            }
        }
        for e in &self.entries {
            if e.dtype == DType::I8 {
                let s = format!("{}.scale", e.name);
                let ok = self
                    .index
                    .get(&s)
                    .map(|&i| &self.entries[i])
                    .is_some_and(|sc| sc.dtype == DType::F32 && e.shape.first().is_some_and(|&n| sc.shape == [n]));
                if !ok {
                    return Err(self.qerr(format!(
                        "int8 tensor `{}` has no F32 `{s}` of shape [{}]",
                        e.name,
                        e.shape.first().copied().unwrap_or(0)
                    )));
                }
            }
        }
        if let Some(c) = self.metadata.get("config") {
            self.config = crate::config_json::parse(c).map_err(|m| QuantError::new(&self.path, Problem::Config(m)))?;
            self.config_from_file = true;
        } else {
            self.notes.push("no configuration in the file: assuming the published StreamVGGT configuration".into());
        }
        Ok(())
    }

    /// Checks the CRC-32 of every `.pth` storage that was borrowed from the map without being
    /// read (opening stays O(header); this reads every byte once). Deflated entries were
    /// checked when decompressed, and safetensors has no checksums.
    pub fn verify(&self) -> Result<(), QuantError> {
        let Some(map) = self.map.as_ref() else { return Ok(()) };
        for u in &self.unchecked {
            let got = crc32fast::hash(&map[u.start..u.end]);
            if got != u.crc32 {
                return Err(self.qerr(format!(
                    "zip entry `{}` is corrupt: CRC-32 {got:08x}, the archive says {:08x}",
                    u.entry, u.crc32
                )));
            }
        }
        Ok(())
    }

    /// Path as given to [`ModelFile::open`].
    /// Drops this process's resident pages of the mapped file (`madvise(MADV_DONTNEED)`), for
    /// when the weights have been repacked into memory of their own: the peak memory then holds
    /// one copy of them, not two. Tensors still read afterwards fault back in from the file.
    /// No-op for weights held in memory (a `.pth` with converted tensors keeps those).
    pub fn release_mapped_pages(&self) -> std::io::Result<()> {
        match &self.map {
            // SAFETY: the map is a read-only shared mapping of a file we never write, so the
            // pages DONTNEED drops are re-read unchanged from the file on the next access; every
            // slice borrowed from the map stays valid.
            Some(m) => unsafe { m.unchecked_advise(memmap2::UncheckedAdvice::DontNeed) },
            None => Ok(()),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn format(&self) -> Format {
        self.format
    }
    /// The configuration from `__metadata__["config"]`, or [`ModelConfig::PUBLISHED`] when the
    /// file has none (an upstream checkpoint); see [`ModelFile::config_mismatch`].
    pub fn config(&self) -> ModelConfig {
        self.config
    }
    /// Whether [`ModelFile::config`] came from the file itself.
    pub fn has_config(&self) -> bool {
        self.config_from_file
    }
    /// For a file without a configuration: why its tensors do not fit the published one
    /// (`None` when they fit or the configuration came from the file).
    pub fn config_mismatch(&self) -> Option<String> {
        if self.config_from_file {
            return None;
        }
        let c = &ModelConfig::PUBLISHED;
        let checks: [(&str, Vec<usize>); 3] = [
            ("aggregator.camera_token", vec![1, 2, 1, c.embed_dim]),
            ("aggregator.patch_embed.patch_embed.proj.weight", vec![c.embed_dim, 3, c.patch_size, c.patch_size]),
            ("aggregator.frame_blocks.0.mlp.fc1.weight", vec![c.mlp_hidden(), c.embed_dim]),
        ];
        for (name, want) in checks {
            match self.get(name) {
                None => return Some(format!("it has no tensor `{name}`")),
                Some(t) if t.shape != want.as_slice() => {
                    return Some(format!("`{name}` is {:?}, the published configuration has {want:?}", t.shape))
                }
                _ => {}
            }
        }
        let depth =
            (0..).take_while(|i| self.index.contains_key(&format!("aggregator.frame_blocks.{i}.norm1.weight"))).count();
        if depth != c.depth {
            return Some(format!("it has {depth} frame blocks, the published configuration has {}", c.depth));
        }
        None
    }
    /// `__metadata__` of a safetensors file (empty for a `.pth`).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }
    /// What loading changed or skipped, for the user to read.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }
    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    fn view<'a>(&'a self, e: &'a Entry) -> TensorView<'a> {
        let bytes: &[u8] = match e.loc {
            Loc::Map { start, end } => self.map.as_ref().map(|m| &m[start..end]).unwrap_or(&[]),
            Loc::Own { buf, start, end } => &bytemuck::cast_slice::<u64, u8>(&self.owned[buf])[start..end],
        };
        TensorView { name: &e.name, dtype: e.dtype, stored_dtype: e.stored, shape: &e.shape, bytes }
    }

    /// The tensors in file order (safetensors: by offset; pth: pickle order).
    pub fn tensors(&self) -> impl Iterator<Item = TensorView<'_>> + '_ {
        self.entries.iter().map(move |e| self.view(e))
    }

    pub fn get(&self, name: &str) -> Option<TensorView<'_>> {
        self.index.get(name).map(|&i| self.view(&self.entries[i]))
    }

    /// A tensor's values as f32 (F32 as is, F16 widened, I8 times its row scale).
    pub fn to_f32(&self, name: &str) -> Option<Vec<f32>> {
        let t = self.get(name)?;
        Some(match t.dtype {
            DType::F32 => f32s(t.bytes),
            DType::F16 => f16s(t.bytes),
            DType::I8 => {
                let s = self.to_f32(&format!("{name}.scale"))?;
                let cols = t.bytes.len() / s.len().max(1);
                t.bytes.iter().enumerate().map(|(i, &q)| q as i8 as f32 * s[i / cols.max(1)]).collect()
            }
            _ => return None,
        })
    }
}

/// `&ModelFile` is the core's weight source: tensors are borrowed for the file's lifetime.
impl<'a> WeightSource<'a> for &'a ModelFile {
    fn tensor(&self, name: &str) -> Option<TensorRef<'a>> {
        let f: &'a ModelFile = self;
        f.get(name).map(|t| TensorRef { dtype: t.dtype, shape: t.shape, bytes: t.bytes })
    }
}

/// Tensors of modules the core does not have (after any `module.`/`model.` prefix).
fn unused(name: &str) -> bool {
    let n = name.strip_prefix("module.").unwrap_or(name);
    let n = n.strip_prefix("model.").unwrap_or(n);
    n.starts_with("track_head.")
}

#[derive(Debug, Clone, Copy)]
enum Storage {
    Map { start: usize, end: usize },
    Own(usize),
}

/// Reads a small zip entry (the pickle, `byteorder`) whole, refusing absurd sizes.
fn read_entry_small(zip: &mut zip::ZipArchive<Cursor<&[u8]>>, name: &str) -> Result<Vec<u8>, String> {
    const LIMIT: u64 = 1 << 30;
    let f = zip.by_name(name).map_err(|e| format!("cannot read: {e}"))?;
    if f.size() > LIMIT {
        return Err(format!("entry of {} bytes is too large", f.size()));
    }
    let mut v = Vec::new();
    f.take(LIMIT).read_to_end(&mut v).map_err(|e| format!("corrupt entry: {e}"))?;
    Ok(v)
}

/// The tensor's elements in row-major order, gathered from any (checked) strides.
fn gather(storage: &[u8], t: &PickledTensor, es: usize) -> Vec<u8> {
    let n = t.numel();
    if t.is_contiguous() {
        let s = t.offset * es;
        return storage[s..s + n * es].to_vec();
    }
    let mut out = Vec::with_capacity(n * es);
    let mut idx = vec![0usize; t.shape.len()];
    for _ in 0..n {
        let e: usize = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
        out.extend_from_slice(&storage[e * es..(e + 1) * es]);
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < t.shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

fn copy_aligned(bytes: &[u8]) -> (Vec<u64>, usize) {
    let mut v = vec![0u64; bytes.len().div_ceil(8)];
    bytemuck::cast_slice_mut::<u64, u8>(&mut v)[..bytes.len()].copy_from_slice(bytes);
    (v, bytes.len())
}

fn widen_bf16(bytes: &[u8]) -> (Vec<u64>, usize) {
    let n = bytes.len() / 2;
    let mut v = vec![0u64; (n * 4).div_ceil(8)];
    let dst: &mut [f32] = &mut bytemuck::cast_slice_mut::<u64, f32>(&mut v)[..n];
    for (d, s) in dst.iter_mut().zip(bytes.chunks_exact(2)) {
        *d = bf16::from_le_bytes([s[0], s[1]]).to_f32();
    }
    (v, n * 4)
}

/// Little-endian f32 values of `bytes` (any alignment).
pub(crate) fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// Little-endian f16 values of `bytes`, widened to f32.
pub(crate) fn f16s(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(2).map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
}
