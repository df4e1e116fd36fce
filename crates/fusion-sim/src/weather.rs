//! Appearance parameters of each CARLA 0.8 weather preset.
//!
//! Weather changes only how surfaces are lit and what lies between them and
//! the lens (haze, rain); geometry, depth and semantics never depend on it.

use crate::carla::Weather;

/// Linear RGB in [0, 1].
pub type Rgb = [f32; 3];

/// Everything the shader needs to know about the weather.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Atmosphere {
    /// Sun elevation above the horizon and azimuth (world yaw it shines
    /// from, CARLA convention), degrees.
    pub sun_elevation_deg: f32,
    pub sun_azimuth_deg: f32,
    pub sun_colour: Rgb,
    /// Direct sunlight strength on a surface facing the sun.
    pub sun_intensity: f32,
    /// Sky light on every surface.
    pub ambient: Rgb,
    pub sky_zenith: Rgb,
    pub sky_horizon: Rgb,
    /// 0 clear .. 1 overcast.
    pub cloudiness: f32,
    /// 0 dry .. 1 soaked: darker, mirror-like road with puddles.
    pub wetness: f32,
    /// 0 none .. 1 downpour: density of rain streaks.
    pub rain: f32,
    /// Distance at which haze hides two thirds of a surface, metres.
    pub visibility_m: f32,
    pub haze_colour: Rgb,
    /// Overall exposure multiplier (darkness).
    pub exposure: f32,
    /// Whether building windows glow (dusk).
    pub lit_windows: bool,
}

fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn scale(a: Rgb, k: f32) -> Rgb {
    [a[0] * k, a[1] * k, a[2] * k]
}

impl Atmosphere {
    pub fn of(weather: Weather) -> Atmosphere {
        use Weather::*;
        let sunset = matches!(
            weather,
            ClearSunset
                | CloudySunset
                | WetSunset
                | WetCloudySunset
                | MidRainSunset
                | HardRainSunset
                | SoftRainSunset
        );
        let (cloudiness, wetness, rain) = match weather {
            ClearNoon | ClearSunset => (0.0, 0.0, 0.0),
            CloudyNoon | CloudySunset => (0.75, 0.0, 0.0),
            WetNoon | WetSunset => (0.1, 0.7, 0.0),
            WetCloudyNoon | WetCloudySunset => (0.75, 0.7, 0.0),
            SoftRainNoon | SoftRainSunset => (0.7, 0.6, 0.3),
            MidRainyNoon | MidRainSunset => (0.85, 0.85, 0.6),
            HardRainNoon | HardRainSunset => (1.0, 1.0, 1.0),
        };
        let mut a = if sunset {
            Atmosphere {
                sun_elevation_deg: 4.0,
                sun_azimuth_deg: 15.0,
                sun_colour: [1.0, 0.5, 0.2],
                sun_intensity: 0.9,
                ambient: [0.32, 0.22, 0.26],
                sky_zenith: [0.18, 0.2, 0.38],
                sky_horizon: [1.0, 0.55, 0.25],
                cloudiness,
                wetness,
                rain,
                visibility_m: 900.0,
                haze_colour: [0.85, 0.5, 0.3],
                exposure: 0.95,
                lit_windows: true,
            }
        } else {
            Atmosphere {
                sun_elevation_deg: 62.0,
                sun_azimuth_deg: 135.0,
                sun_colour: [1.0, 0.97, 0.9],
                sun_intensity: 0.75,
                ambient: [0.42, 0.46, 0.52],
                sky_zenith: [0.3, 0.5, 0.85],
                sky_horizon: [0.75, 0.85, 0.95],
                cloudiness,
                wetness,
                rain,
                visibility_m: 1500.0,
                haze_colour: [0.78, 0.84, 0.9],
                exposure: 1.0,
                lit_windows: false,
            }
        };
        // Clouds dim the sun, grey the sky and thicken the haze; rain more so.
        let grey = if sunset {
            [0.42, 0.33, 0.32]
        } else {
            [0.62, 0.64, 0.66]
        };
        a.sun_intensity *= 1.0 - 0.8 * cloudiness;
        a.sky_zenith = mix(a.sky_zenith, scale(grey, 0.8), cloudiness * 0.9);
        a.sky_horizon = mix(a.sky_horizon, grey, cloudiness * 0.7);
        a.haze_colour = mix(a.haze_colour, grey, cloudiness * 0.6);
        a.ambient = scale(a.ambient, 1.0 - 0.15 * cloudiness);
        a.visibility_m /= 1.0 + 6.0 * rain + 1.5 * cloudiness;
        a.exposure *= 1.0 - 0.25 * rain - (if sunset { 0.2 * cloudiness } else { 0.0 });
        a
    }

    /// Unit vector pointing from the scene towards the sun (world frame).
    pub fn sun_direction(&self) -> [f32; 3] {
        let el = self.sun_elevation_deg.to_radians();
        let az = self.sun_azimuth_deg.to_radians();
        [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mid_rain_sunset_is_darker_wetter_and_hazier_than_clear_noon() {
        let noon = Atmosphere::of(Weather::ClearNoon);
        let rain = Atmosphere::of(Weather::MidRainSunset);
        assert!(rain.exposure < 0.7 * noon.exposure);
        assert!(rain.wetness > 0.8 && noon.wetness == 0.0);
        assert!(rain.rain > 0.5 && noon.rain == 0.0);
        assert!(rain.visibility_m < 200.0 && noon.visibility_m > 1000.0);
        assert!(rain.sun_elevation_deg < 10.0);
    }
}
