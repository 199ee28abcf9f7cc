//! The star catalog: the shipped Hipparcos subset (V <= 7, `data/README.md`), lookup by HIP id,
//! proper motion to the epoch of an exposure, and field-of-view queries through a spatial index.
//!
//! Positions are ICRS at J1991.25 with proper motions (`pmra` includes `cos dec`); they are
//! carried linearly to the epoch asked for (ample at these rates: data/README.md). The index
//! splits the sky into declination zones of one degree, each sorted by right ascension, so a
//! field query touches only the few zones and RA ranges the field's cone overlaps.

use crate::measurement::detector::Detector;
use crate::measurement::geometry::{radec_to_unit, unit_to_radec};
use nalgebra::{UnitQuaternion, Vector3};
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use thiserror::Error;

/// The shipped catalog file, compiled into the binary so nothing is read at run time.
const HIPPARCOS_CSV: &str = include_str!("../../data/hipparcos_v7.csv");

/// Catalogue epoch of Hipparcos positions (Julian year).
pub const CATALOG_EPOCH_JYEAR: f64 = 1991.25;

/// B-V used for the 8 stars whose catalogue entry has no colour: 0.55 mag, the median of the
/// shipped catalogue's colours. Such stars carry `colour_known = false`.
pub const DEFAULT_B_V: f64 = 0.55;

const MAS_TO_RAD: f64 = PI / (180.0 * 3600.0 * 1000.0);
const ZONE_HEIGHT_RAD: f64 = PI / 180.0;

/// One catalogue star.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CatalogStar {
    pub hip: u32,
    pub ra_rad: f64,
    pub dec_rad: f64,
    /// Proper motion in RA times cos(dec), mas/yr.
    pub pmra_mas_yr: f64,
    /// Proper motion in declination, mas/yr.
    pub pmdec_mas_yr: f64,
    /// Johnson V magnitude.
    pub vmag: f64,
    /// Johnson B-V colour (the paper's `p1`); [`DEFAULT_B_V`] where unknown.
    pub b_v: f64,
    /// Whether the catalogue gives a colour for this star.
    pub colour_known: bool,
}

impl CatalogStar {
    /// ICRS unit vector at the catalogue epoch.
    pub fn unit_vector_catalog_epoch(&self) -> Vector3<f64> {
        radec_to_unit(self.ra_rad, self.dec_rad)
    }

    /// ICRS unit vector carried by proper motion to `epoch_jyear` (Julian year, e.g. 2026.95).
    pub fn unit_vector_at(&self, epoch_jyear: f64) -> Vector3<f64> {
        let dt = epoch_jyear - CATALOG_EPOCH_JYEAR;
        let (sa, ca) = self.ra_rad.sin_cos();
        let (sd, cd) = self.dec_rad.sin_cos();
        let east = Vector3::new(-sa, ca, 0.0);
        let north = Vector3::new(-sd * ca, -sd * sa, cd);
        let p = Vector3::new(cd * ca, cd * sa, sd);
        (p + (east * self.pmra_mas_yr + north * self.pmdec_mas_yr) * (MAS_TO_RAD * dt)).normalize()
    }
}

/// A catalogue file that cannot be used.
#[derive(Debug, Error)]
pub enum CatalogError {
    #[error("catalog line {line}: {message}")]
    Parse { line: usize, message: String },
    #[error("catalog is empty")]
    Empty,
}

/// A star that falls on the detector for a given attitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StarInView {
    pub star: CatalogStar,
    /// ICRS unit vector at the requested epoch.
    pub icrs: Vector3<f64>,
    /// True (undistorted) centroid in the pixel frame.
    pub x_px: f64,
    pub y_px: f64,
}

/// The catalogue with its spatial index.
#[derive(Debug, Clone)]
pub struct Catalog {
    /// Sorted by HIP id.
    stars: Vec<CatalogStar>,
    /// Per declination zone (south to north): star indices sorted by RA.
    zones: Vec<Vec<(f64, usize)>>,
    /// Largest total proper motion in the catalogue (mas/yr), to pad queries.
    max_proper_motion_mas_yr: f64,
}

impl Catalog {
    /// The shipped Hipparcos V <= 7 catalogue (15 544 stars).
    pub fn hipparcos() -> Result<Self, CatalogError> {
        Self::parse(HIPPARCOS_CSV)
    }

    /// Parse catalogue CSV text (`hip,ra_deg,dec_deg,pmra_mas_yr,pmdec_mas_yr,vmag,b_v`).
    pub fn parse(text: &str) -> Result<Self, CatalogError> {
        let mut stars = Vec::new();
        for (index, line) in text.lines().enumerate().skip(1) {
            if line.trim().is_empty() {
                continue;
            }
            let fail = |message: String| CatalogError::Parse {
                line: index + 1,
                message,
            };
            let fields: Vec<&str> = line.split(',').collect();
            if fields.len() != 7 {
                return Err(fail(format!("{} fields, expected 7", fields.len())));
            }
            let num = |k: usize| -> Result<f64, CatalogError> {
                fields[k]
                    .trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| fail(format!("field {} `{}` is not a number", k + 1, fields[k])))
            };
            let hip = fields[0]
                .trim()
                .parse::<u32>()
                .map_err(|_| fail(format!("HIP id `{}` is not a number", fields[0])))?;
            let colour = fields[6].trim();
            let (b_v, colour_known) = if colour.is_empty() {
                (DEFAULT_B_V, false)
            } else {
                (num(6)?, true)
            };
            stars.push(CatalogStar {
                hip,
                ra_rad: num(1)?.to_radians(),
                dec_rad: num(2)?.to_radians(),
                pmra_mas_yr: num(3)?,
                pmdec_mas_yr: num(4)?,
                vmag: num(5)?,
                b_v,
                colour_known,
            });
        }
        if stars.is_empty() {
            return Err(CatalogError::Empty);
        }
        stars.sort_by_key(|s| s.hip);
        let zone_count = (PI / ZONE_HEIGHT_RAD).round() as usize;
        let mut zones = vec![Vec::new(); zone_count];
        let mut max_pm: f64 = 0.0;
        for (i, s) in stars.iter().enumerate() {
            zones[Self::zone_of(s.dec_rad, zone_count)].push((s.ra_rad, i));
            max_pm = max_pm.max(s.pmra_mas_yr.hypot(s.pmdec_mas_yr));
        }
        for zone in &mut zones {
            zone.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        Ok(Self {
            stars,
            zones,
            max_proper_motion_mas_yr: max_pm,
        })
    }

    fn zone_of(dec: f64, zone_count: usize) -> usize {
        (((dec + FRAC_PI_2) / ZONE_HEIGHT_RAD) as usize).min(zone_count - 1)
    }

    /// Number of stars.
    pub fn len(&self) -> usize {
        self.stars.len()
    }

    /// Whether the catalogue has no stars.
    pub fn is_empty(&self) -> bool {
        self.stars.is_empty()
    }

    /// All stars, sorted by HIP id.
    pub fn stars(&self) -> &[CatalogStar] {
        &self.stars
    }

    /// The star with this HIP id, if the catalogue has it.
    pub fn get(&self, hip: u32) -> Option<&CatalogStar> {
        self.stars
            .binary_search_by_key(&hip, |s| s.hip)
            .ok()
            .map(|i| &self.stars[i])
    }

    /// Stars within `radius_rad` of `centre` at `epoch_jyear` (indices into [`Catalog::stars`]).
    pub fn cone(&self, centre: &Vector3<f64>, radius_rad: f64, epoch_jyear: f64) -> Vec<usize> {
        let centre = centre.normalize();
        let drift =
            self.max_proper_motion_mas_yr * MAS_TO_RAD * (epoch_jyear - CATALOG_EPOCH_JYEAR).abs();
        let search = radius_rad + drift + 1e-9;
        let (ra0, dec0) = unit_to_radec(&centre);
        let zone_count = self.zones.len();
        let lo = Self::zone_of((dec0 - search).max(-FRAC_PI_2), zone_count);
        let hi = Self::zone_of((dec0 + search).min(FRAC_PI_2), zone_count);
        let cos_radius = radius_rad.cos();
        let mut found = Vec::new();
        let mut consider = |i: usize| {
            let v = self.stars[i].unit_vector_at(epoch_jyear);
            if v.dot(&centre) >= cos_radius {
                found.push(i);
            }
        };
        for zone_index in lo..=hi {
            let zone = &self.zones[zone_index];
            // Widest RA half-range the cone spans within this zone (at the zone edge nearer a pole).
            let zone_south = -FRAC_PI_2 + zone_index as f64 * ZONE_HEIGHT_RAD;
            let max_abs_dec = zone_south.abs().max((zone_south + ZONE_HEIGHT_RAD).abs());
            let full_circle =
                search >= FRAC_PI_2 - max_abs_dec || max_abs_dec + search >= FRAC_PI_2;
            let half_width = if full_circle {
                PI
            } else {
                (search.sin() / max_abs_dec.cos()).clamp(-1.0, 1.0).asin()
            };
            if half_width >= PI {
                zone.iter().for_each(|&(_, i)| consider(i));
                continue;
            }
            let (start, end) = (ra0 - half_width, ra0 + half_width);
            let mut scan = |from: f64, to: f64| {
                let first = zone.partition_point(|&(ra, _)| ra < from);
                for &(ra, i) in &zone[first..] {
                    if ra > to {
                        break;
                    }
                    consider(i);
                }
            };
            if start < 0.0 {
                scan(start + TAU, TAU);
                scan(0.0, end);
            } else if end >= TAU {
                scan(start, TAU);
                scan(0.0, end - TAU);
            } else {
                scan(start, end);
            }
        }
        found
    }

    /// Stars on the detector for the attitude `q_stu_icrs` at an epoch, brighter than or equal
    /// to `max_vmag`, with their true centroids (eq 2, 10-11, in pixels).
    pub fn stars_in_view(
        &self,
        q_stu_icrs: &UnitQuaternion<f64>,
        detector: &Detector,
        max_vmag: f64,
        epoch_jyear: f64,
    ) -> Vec<StarInView> {
        let boresight = q_stu_icrs.inverse() * Vector3::z();
        let focal = detector.focal_px();
        self.cone(&boresight, detector.corner_half_angle(), epoch_jyear)
            .into_iter()
            .filter_map(|i| {
                let star = self.stars[i];
                if star.vmag > max_vmag {
                    return None;
                }
                let icrs = star.unit_vector_at(epoch_jyear);
                let z = q_stu_icrs * icrs;
                if z.z <= 0.0 {
                    return None;
                }
                let (x_px, y_px) = (focal * z.x / z.z, focal * z.y / z.z);
                detector.contains(x_px, y_px).then_some(StarInView {
                    star,
                    icrs,
                    x_px,
                    y_px,
                })
            })
            .collect()
    }
}

/// Julian year of a time given in seconds since J2000.0 (TT), for proper motion.
pub fn julian_year_from_j2000_seconds(seconds: f64) -> f64 {
    2000.0 + seconds / (365.25 * 86400.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::measurement::geometry::attitude_from_boresight;
    use crate::support::rng::SimRng;

    #[test]
    fn loads_the_shipped_catalog() {
        let c = Catalog::hipparcos().unwrap();
        assert_eq!(c.len(), 15_544);
        let no_colour: Vec<u32> = c
            .stars()
            .iter()
            .filter(|s| !s.colour_known)
            .map(|s| s.hip)
            .collect();
        assert_eq!(
            no_colour,
            vec![20472, 21078, 26220, 29951, 32609, 67261, 75842, 76001]
        );
        let sirius = c.get(32349).unwrap();
        assert!((sirius.vmag + 1.09).abs() < 0.01);
        assert!(c.get(1).is_none());
    }

    #[test]
    fn proper_motion_moves_barnards_neighbourhood_star_by_the_catalogued_amount() {
        // HIP 57939 has the largest proper motion in the file (about 7.06 arcsec/yr, data/README.md).
        let c = Catalog::hipparcos().unwrap();
        let s = c.get(57939).unwrap();
        let moved = s
            .unit_vector_at(2026.0)
            .angle(&s.unit_vector_catalog_epoch());
        let want = s.pmra_mas_yr.hypot(s.pmdec_mas_yr) * MAS_TO_RAD * (2026.0 - 1991.25);
        assert!((moved - want).abs() < 1e-3 * want, "{moved} vs {want}");
        assert!((moved.to_degrees() * 3600.0 - 245.0).abs() < 1.0);
    }

    #[test]
    fn cone_query_equals_a_brute_force_scan() {
        let c = Catalog::hipparcos().unwrap();
        let mut rng = SimRng::new(12);
        for trial in 0..60 {
            // Include the poles and the RA wrap.
            let (ra, dec) = match trial {
                0 => (0.0, FRAC_PI_2 - 0.01),
                1 => (0.001, -FRAC_PI_2 + 0.02),
                2 => (TAU - 0.01, 0.3),
                _ => (rng.uniform_in(0.0, TAU), rng.uniform_in(-1.0, 1.0).asin()),
            };
            let centre = radec_to_unit(ra, dec);
            let radius = rng.uniform_in(0.01, 0.2);
            let epoch = 2026.5;
            let mut got = c.cone(&centre, radius, epoch);
            got.sort_unstable();
            let want: Vec<usize> = (0..c.len())
                .filter(|&i| c.stars()[i].unit_vector_at(epoch).dot(&centre) >= radius.cos())
                .collect();
            assert_eq!(got, want, "trial {trial}");
        }
    }

    #[test]
    fn stars_per_field_match_the_catalog_density() {
        // data/README.md: a square 8x8 deg field holds 13.7 stars with V <= 6.5 on average.
        let c = Catalog::hipparcos().unwrap();
        let d = Detector::default();
        let mut rng = SimRng::new(99);
        let trials = 3000;
        let mut total = 0usize;
        for _ in 0..trials {
            let q = attitude_from_boresight(
                rng.uniform_in(0.0, TAU),
                rng.uniform_in(-1.0, 1.0).asin(),
                rng.uniform_in(0.0, TAU),
            );
            let view = c.stars_in_view(&q, &d, 6.5, 2026.0);
            for s in &view {
                assert!(d.contains(s.x_px, s.y_px));
            }
            total += view.len();
        }
        let mean = total as f64 / trials as f64;
        // Poisson-ish spread of the field count (sd about 7) over 3000 fields: +-0.4 is 3 sigma.
        assert!((mean - 13.7).abs() < 0.5, "mean {mean}");
    }
}
