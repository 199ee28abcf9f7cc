//! The rules of csv-formats.md §1.1 / §1.1a and icd-telemetry.md §3.3 against the golden vectors
//! of `protocols/vectors/icd.json` (from the independent `gen_icd_vectors.py`): the gnomonic
//! projection with one `f_px`, proper motion carried linearly from J1991.25 with `pmra`
//! including cos(dec), and quantisation (the binary value is rounded, the raw integer is
//! range-checked).

// Test code: unwrap, expect and long test functions allowed.
#![cfg_attr(
    test,
    allow(clippy::unwrap_used, clippy::expect_used, clippy::too_many_lines)
)]

use nalgebra::Vector3;
use serde_json::Value;
use stu_hil::measurement::catalog::CatalogStar;
use stu_hil::measurement::detector::Detector;
use stu_hil::measurement::geometry::project;
use stu_protocols::{EncodeError, Exposure, Star};

fn vectors() -> Value {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/protocols/vectors/icd.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(f(&v[0]), f(&v[1]), f(&v[2]))
}

#[test]
fn projection_uses_one_focal_length_and_no_sign_flip() {
    let v = vectors();
    let p = &v["projection"];
    let d = Detector::new(p["pixels"].as_u64().unwrap() as u32, f(&p["fov_deg"])).unwrap();
    assert!(
        (d.focal_px() - f(&p["f_px"])).abs() < 1e-9,
        "{}",
        d.focal_px()
    );
    for c in p["cases"].as_array().unwrap() {
        let got =
            project(&vec3(&c["direction"])).map(|(x, y)| (x * d.focal_px(), y * d.focal_px()));
        match (&c["px"], got) {
            (Value::Null, None) => {}
            (px, Some((x, y))) if !px.is_null() => {
                assert!(
                    (x - f(&px[0])).abs() < 1e-9 && (y - f(&px[1])).abs() < 1e-9,
                    "{c}: {x} {y}"
                );
            }
            (px, got) => panic!("{c}: expected {px}, got {got:?}"),
        }
    }
}

#[test]
fn proper_motion_is_linear_from_j1991_25_with_pmra_times_cos_dec() {
    let v = vectors();
    let cases = v["proper_motion"].as_array().unwrap();
    assert!(cases.len() >= 20);
    for c in cases {
        let star = CatalogStar {
            hip: 1,
            ra_rad: f(&c["ra_deg"]).to_radians(),
            dec_rad: f(&c["dec_deg"]).to_radians(),
            pmra_mas_yr: f(&c["pmra_mas_yr"]),
            pmdec_mas_yr: f(&c["pmdec_mas_yr"]),
            vmag: 5.0,
            b_v: 0.5,
            colour_known: true,
        };
        let got = star.unit_vector_at(f(&c["epoch_jyear"]));
        let want = vec3(&c["unit_vector"]);
        assert!((got - want).norm() < 1e-14, "{c}: {got:?}");
    }
}

fn encode(field: &str, value: f64) -> Result<i64, EncodeError> {
    let mut e = Exposure {
        counter: 0,
        time_us: 0,
        ccd_temp_c: 0.0,
        optics_temp_c: 0.0,
        attitude: None,
        stars: vec![Star {
            hip: 1,
            x_px: 0.0,
            y_px: 0.0,
            mag: 1.0,
        }],
    };
    match field {
        "ccd_temp_c" => e.ccd_temp_c = value,
        _ => e.stars[0].x_px = value,
    }
    let mut out = Vec::new();
    e.encode_message(&mut out)?;
    // ICD-TM §3: CCD temperature i16 at offset 13; the first star's x_px i24 at 35 + 4.
    Ok(match field {
        "ccd_temp_c" => i64::from(i16::from_be_bytes([out[13], out[14]])),
        _ => {
            let b = &out[39..42];
            let raw = (i32::from(b[0]) << 16) | (i32::from(b[1]) << 8) | i32::from(b[2]);
            i64::from((raw << 8) >> 8)
        }
    })
}

#[test]
fn quantisation_rounds_the_binary_value_and_range_checks_the_raw_integer() {
    let v = vectors();
    for c in v["quantisation"].as_array().unwrap() {
        let got = encode(c["field"].as_str().unwrap(), f(&c["value"]));
        match c["raw"].as_i64() {
            Some(raw) => assert_eq!(got, Ok(raw), "{c}"),
            None => assert!(
                matches!(got, Err(EncodeError::OutOfRange { .. })),
                "{c}: {got:?}"
            ),
        }
    }
}
