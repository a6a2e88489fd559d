//! Geographic points and the local East-North-Up frame the flight model works in.
//!
//! Missions span a few hundred metres to a few kilometres, so a local tangent plane around the home
//! point is enough: north and east offsets use the WGS-84 meridional and prime-vertical radii of
//! curvature at the home latitude (an equirectangular projection on the ellipsoid). For points within
//! `r` of home at latitude `φ0` the relative error of a distance is below `(r / 6.37e6 m) · |tan φ0|`
//! plus second-order terms: at 45° and 1 km that is 1.6e-4, 16 cm per km; at 10 km, 1.6 %. Plans are
//! therefore limited to [`MAX_RANGE_M`] from home.

/// WGS-84 semi-major axis, metres.
const WGS84_A: f64 = 6_378_137.0;
/// WGS-84 first eccentricity squared.
const WGS84_E2: f64 = 6.694_379_990_14e-3;

/// Farthest a point may be from home for the local frame to stay accurate (error ≤ ~0.3 % at 45°).
pub const MAX_RANGE_M: f64 = 20_000.0;

/// A position in metres east, north and up of the home point.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Enu {
    pub east: f64,
    pub north: f64,
    pub up: f64,
}

impl Enu {
    pub const fn new(east: f64, north: f64, up: f64) -> Self {
        Enu { east, north, up }
    }

    /// Straight-line distance in metres.
    pub fn distance(self, other: Enu) -> f64 {
        (self - other).norm()
    }

    /// Horizontal (east-north) distance in metres.
    pub fn horizontal_distance(self, other: Enu) -> f64 {
        (self.east - other.east).hypot(self.north - other.north)
    }

    pub fn norm(self) -> f64 {
        (self.east * self.east + self.north * self.north + self.up * self.up).sqrt()
    }

    pub fn scale(self, k: f64) -> Enu {
        Enu::new(self.east * k, self.north * k, self.up * k)
    }

    pub fn dot(self, o: Enu) -> f64 {
        self.east * o.east + self.north * o.north + self.up * o.up
    }
}

impl std::ops::Add for Enu {
    type Output = Enu;
    fn add(self, o: Enu) -> Enu {
        Enu::new(self.east + o.east, self.north + o.north, self.up + o.up)
    }
}

impl std::ops::Sub for Enu {
    type Output = Enu;
    fn sub(self, o: Enu) -> Enu {
        Enu::new(self.east - o.east, self.north - o.north, self.up - o.up)
    }
}

/// The local tangent frame anchored at a reference latitude/longitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFrame {
    lat0_deg: f64,
    lon0_deg: f64,
    /// Metres per radian of latitude (meridional radius of curvature).
    m_per_rad_north: f64,
    /// Metres per radian of longitude (prime-vertical radius times cos φ0).
    m_per_rad_east: f64,
}

impl LocalFrame {
    pub fn new(lat0_deg: f64, lon0_deg: f64) -> Self {
        let phi = lat0_deg.to_radians();
        let w = 1.0 - WGS84_E2 * phi.sin().powi(2);
        let meridional = WGS84_A * (1.0 - WGS84_E2) / w.powf(1.5);
        let prime_vertical = WGS84_A / w.sqrt();
        LocalFrame { lat0_deg, lon0_deg, m_per_rad_north: meridional, m_per_rad_east: prime_vertical * phi.cos() }
    }

    /// East/north of a latitude/longitude, `up` metres above the reference.
    pub fn to_enu(&self, lat_deg: f64, lon_deg: f64, up: f64) -> Enu {
        let mut dlon = lon_deg - self.lon0_deg;
        // A plan straddling the antimeridian must not look 40 000 km wide.
        if dlon > 180.0 {
            dlon -= 360.0;
        } else if dlon < -180.0 {
            dlon += 360.0;
        }
        Enu::new(
            dlon.to_radians() * self.m_per_rad_east,
            (lat_deg - self.lat0_deg).to_radians() * self.m_per_rad_north,
            up,
        )
    }

    /// Latitude and longitude (degrees) of a local position; the exact inverse of [`Self::to_enu`].
    pub fn to_lat_lon(&self, p: Enu) -> (f64, f64) {
        let lat = self.lat0_deg + (p.north / self.m_per_rad_north).to_degrees();
        let mut lon = self.lon0_deg + (p.east / self.m_per_rad_east).to_degrees();
        if lon > 180.0 {
            lon -= 360.0;
        } else if lon < -180.0 {
            lon += 360.0;
        }
        (lat, lon)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_degree_of_latitude_at_the_equator_is_the_meridional_arc() {
        let f = LocalFrame::new(0.0, 0.0);
        let p = f.to_enu(1.0, 0.0, 0.0);
        // WGS-84 meridian arc from 0° to 1° is 110 574 m; the local radius at 0° gives 110 574.3 m.
        assert!((p.north - 110_574.3).abs() < 1.0, "{}", p.north);
        assert_eq!(p.east, 0.0);
    }

    #[test]
    fn one_degree_of_longitude_at_60_degrees_is_about_55_8_km() {
        let f = LocalFrame::new(60.0, 10.0);
        let p = f.to_enu(60.0, 11.0, 0.0);
        // Length of a degree of longitude on WGS-84 at 60°: 55 800 m.
        assert!((p.east - 55_800.0).abs() < 10.0, "{}", p.east);
    }

    #[test]
    fn to_lat_lon_inverts_to_enu() {
        let f = LocalFrame::new(52.1, 5.2);
        let p = Enu::new(350.0, -120.0, 0.0);
        let (lat, lon) = f.to_lat_lon(p);
        let q = f.to_enu(lat, lon, 0.0);
        assert!(p.distance(q) < 1e-6);
    }

    #[test]
    fn antimeridian_is_crossed_the_short_way() {
        let f = LocalFrame::new(0.0, 179.9999);
        let p = f.to_enu(0.0, -179.9999, 0.0);
        assert!(p.east > 0.0 && p.east < 30.0, "{}", p.east);
    }
}
