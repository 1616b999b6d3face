//! The MAT-file reader (src/io/mat.rs): a round trip of files written by SciPy's `savemat`
//! (tests/parity/mat_fixtures.py, with and without compression), files built byte by byte here
//! for what SciPy never writes (big-endian, a `double` class stored as narrower integers), and
//! errors that name the file and the variable.
use std::path::{Path, PathBuf};
use std::process::Command;

use vismvsnet::io::mat::{parse_mat_bytes, read_mat, MatClass};

use crate::common;

/// The manifest of mat_fixtures.py.
#[derive(serde::Deserialize)]
struct Manifest {
    vars: std::collections::BTreeMap<String, ManifestVar>,
    skipped: Vec<String>,
}

#[derive(serde::Deserialize)]
struct ManifestVar {
    class: String,
    logical: bool,
    dims: Vec<usize>,
    /// In C order of the indices.
    values: Vec<f64>,
}

fn scipy_fixtures(dir: &Path) -> Manifest {
    let status = Command::new(common::python())
        .arg(common::root().join("tests/parity/mat_fixtures.py"))
        .arg("--out")
        .arg(dir)
        .status()
        .expect("run tests/parity/mat_fixtures.py with .venv/bin/python");
    assert!(status.success(), "mat_fixtures.py failed");
    serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn mat_reads_scipy_savemat_files_compressed_and_not() {
    let tmp = common::tmpdir();
    let manifest = scipy_fixtures(tmp.path());
    for name in ["plain.mat", "compressed.mat"] {
        let path = tmp.path().join(name);
        let file = read_mat(&path).unwrap();
        for (var, want) in &manifest.vars {
            let v = file.get(var).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(v.class.name(), want.class, "{name}: {var}");
            assert_eq!(v.logical, want.logical, "{name}: {var}");
            assert_eq!(v.dims, want.dims, "{name}: {var}");
            // Iterating the array visits its indices in C order: the values must come in the
            // order NumPy lists them, which checks the column-major layout, not only the values.
            let got: Vec<f64> = v.to_f64().iter().copied().collect();
            assert_eq!(got, want.values, "{name}: {var}");
        }
        let mask = file.array_bool("ObsMask", 3).unwrap();
        let want: Vec<bool> = manifest.vars["ObsMask"]
            .values
            .iter()
            .map(|&x| x != 0.0)
            .collect();
        assert_eq!(mask.iter().copied().collect::<Vec<_>>(), want);
        assert_eq!(mask.shape(), &[5, 4, 3]);
        // A 1x4 row and a 4x1 column both read as the plane's four values.
        assert_eq!(file.vector("P", 4).unwrap(), manifest.vars["P"].values);
        assert_eq!(
            file.vector("Pcol", 4).unwrap(),
            manifest.vars["Pcol"].values
        );
        assert_eq!(file.vector("Res", 1).unwrap(), vec![0.2]);
        let bb = file.array_f64("BB", &[2, 3]).unwrap();
        assert_eq!(bb[[1, 2]], manifest.vars["BB"].values[5]);
        for s in &manifest.skipped {
            let e = file.get(s).unwrap_err().to_string();
            assert!(
                e.contains(name) && e.contains(&format!("{s:?}")) && e.contains("only numeric"),
                "{e}"
            );
        }
    }
}

/// Errors that name the file and the variable: a missing variable, a wrong shape, a wrong size.
#[test]
fn mat_errors_name_the_file_and_the_variable() {
    let tmp = common::tmpdir();
    scipy_fixtures(tmp.path());
    let path = tmp.path().join("compressed.mat");
    let file = read_mat(&path).unwrap();
    let e = file.get("ObsMsk").unwrap_err().to_string();
    assert!(
        e.contains("compressed.mat") && e.contains("\"ObsMsk\"") && e.contains("BB"),
        "{e}"
    );
    let e = file.array_f64("BB", &[3, 2]).unwrap_err().to_string();
    assert!(e.contains("\"BB\" is 2x3, expected 3x2"), "{e}");
    let e = file.vector("P", 3).unwrap_err().to_string();
    assert!(e.contains("\"P\" has 4 values (1x4), expected 3"), "{e}");
    let e = file.array_bool("BB", 3).unwrap_err().to_string();
    assert!(e.contains("expected 3 dimensions"), "{e}");
    // A truncated compressed file: an error at a byte offset naming the file, no panic.
    let bytes = std::fs::read(&path).unwrap();
    for cut in [100, 128 + 4, 200, bytes.len() / 2, bytes.len() - 3] {
        let e = parse_mat_bytes(&bytes[..cut], &path)
            .unwrap_err()
            .to_string();
        assert!(e.contains("compressed.mat"), "cut at {cut}: {e}");
    }
    // Not a MAT-file at all, and a version 7.3 (HDF5) header.
    let e = parse_mat_bytes(&[0u8; 300], &path).unwrap_err().to_string();
    assert!(e.contains("not a level-5 MAT-file"), "{e}");
    let mut v73 = header("MATLAB 7.3 MAT-file, Platform: GLNXA64", true);
    v73[124..126].copy_from_slice(&0x0200u16.to_le_bytes());
    let e = parse_mat_bytes(&v73, &path).unwrap_err().to_string();
    assert!(e.contains("7.3 (HDF5)"), "{e}");
}

// A minimal level-5 writer for the byte-level cases.

fn word(le: bool, v: u32) -> [u8; 4] {
    if le {
        v.to_le_bytes()
    } else {
        v.to_be_bytes()
    }
}

fn header(text: &str, le: bool) -> Vec<u8> {
    let mut h = vec![b' '; 116];
    h[..text.len()].copy_from_slice(text.as_bytes());
    h.extend([0u8; 8]);
    h.extend(if le {
        0x0100u16.to_le_bytes()
    } else {
        0x0100u16.to_be_bytes()
    });
    h.extend(if le { *b"IM" } else { *b"MI" });
    h
}

/// A sub-element: the small format for at most 4 bytes, else a tag and the data padded to 8.
fn sub(le: bool, ty: u32, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    if data.len() <= 4 {
        out.extend(word(le, ((data.len() as u32) << 16) | ty));
        out.extend(data);
        out.resize(8, 0);
        return out;
    }
    out.extend(word(le, ty));
    out.extend(word(le, data.len() as u32));
    out.extend(data);
    out.resize(out.len().div_ceil(8) * 8, 0);
    out
}

/// An miMATRIX of class `class` (flags ORed in), dimensions, name, and the real part stored as
/// element type `ty` with bytes `real`.
fn matrix(le: bool, class: u32, dims: &[i32], name: &str, ty: u32, real: &[u8]) -> Vec<u8> {
    let mut flags = word(le, class).to_vec();
    flags.extend([0u8; 4]);
    let mut body = sub(le, 6, &flags);
    let d: Vec<u8> = dims.iter().flat_map(|&x| word(le, x as u32)).collect();
    body.extend(sub(le, 5, &d));
    body.extend(sub(le, 1, name.as_bytes()));
    body.extend(sub(le, ty, real));
    let mut out = word(le, 14).to_vec();
    out.extend(word(le, body.len() as u32));
    out.extend(body);
    out
}

#[test]
fn mat_big_endian_with_narrowed_storage_types() {
    let path = PathBuf::from("handmade.mat");
    let le = false;
    let mut f = header("MATLAB 5.0 MAT-file, handmade big-endian", le);
    // A double 2x3 stored as miUINT8 (what MATLAB writes for small non-negative integers).
    f.extend(matrix(le, 6, &[2, 3], "BB", 2, &[1, 2, 3, 4, 5, 6]));
    // A double 1x3 stored as miINT16.
    let r: Vec<u8> = [-7i16, 300, 2]
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    f.extend(matrix(le, 6, &[1, 3], "R", 3, &r));
    // A logical 2x2x2 (class uint8 with the logical flag) as miUINT8.
    f.extend(matrix(
        le,
        9 | (1 << 9),
        &[2, 2, 2],
        "M",
        2,
        &[1, 0, 0, 1, 1, 1, 0, 0],
    ));
    // A single 1x1 as miSINGLE: 4 bytes, so a small data element.
    f.extend(matrix(le, 7, &[1, 1], "S", 7, &1.5f32.to_be_bytes()));
    let file = parse_mat_bytes(&f, &path).unwrap();
    let bb = file.array_f64("BB", &[2, 3]).unwrap();
    // Column-major: BB(1,:) = 1 3 5, BB(2,:) = 2 4 6.
    assert_eq!(
        bb.iter().copied().collect::<Vec<_>>(),
        [1., 3., 5., 2., 4., 6.]
    );
    assert_eq!(file.get("BB").unwrap().class, MatClass::Double);
    assert_eq!(file.vector("R", 3).unwrap(), [-7., 300., 2.]);
    let m = file.get("M").unwrap();
    assert!(m.logical);
    let mask = file.array_bool("M", 3).unwrap();
    // M(i,j,k) at i + 2j + 4k: M(1,1,1)=1, M(2,1,1)=0, M(1,2,1)=0, M(2,2,1)=1, M(:,:,2) = [1 0; 1 0].
    assert!(mask[[0, 0, 0]] && !mask[[1, 0, 0]] && !mask[[0, 1, 0]] && mask[[1, 1, 0]]);
    assert!(mask[[0, 0, 1]] && mask[[1, 0, 1]] && !mask[[0, 1, 1]] && !mask[[1, 1, 1]]);
    assert_eq!(file.vector("S", 1).unwrap(), [1.5]);
    // A uint8 class whose stored miINT16 value does not fit: an error naming the variable.
    let mut bad = header("MATLAB 5.0 MAT-file", true);
    bad.extend(matrix(true, 9, &[1, 1], "U", 3, &300i16.to_le_bytes()));
    let e = parse_mat_bytes(&bad, &path).unwrap_err().to_string();
    assert!(
        e.contains("handmade.mat") && e.contains("\"U\"") && e.contains("300"),
        "{e}"
    );
    // Fewer values than the dimensions say.
    let mut short = header("MATLAB 5.0 MAT-file", true);
    short.extend(matrix(true, 6, &[2, 2], "Q", 2, &[1, 2, 3]));
    let e = parse_mat_bytes(&short, &path).unwrap_err().to_string();
    assert!(e.contains("\"Q\": 3 values for dimensions 2x2"), "{e}");
}
