//! Colours for looking at data: CARLA's semantic palette and a
//! logarithmic depth view.

use fusion_sim::TagSet;

/// CARLA's colour for semantic tag `tag` of `tags` (the Cityscapes palette
/// CARLA's `CityScapesPalette` converter uses). Unknown tags are magenta.
pub fn tag_colour(tags: TagSet, tag: u8) -> [u8; 3] {
    let name = tags.tag_names().get(tag as usize).copied().unwrap_or("");
    match name {
        "Unlabeled" => [0, 0, 0],
        "Building" => [70, 70, 70],
        "Fence" => [100, 40, 40],
        "Other" => [55, 90, 80],
        "Pedestrian" => [220, 20, 60],
        "Pole" => [153, 153, 153],
        "RoadLine" => [157, 234, 50],
        "Road" | "Roads" => [128, 64, 128],
        "SideWalk" | "SideWalks" => [244, 35, 232],
        "Vegetation" => [107, 142, 35],
        "Vehicles" | "Car" => [0, 0, 142],
        "Wall" => [102, 102, 156],
        "TrafficSign" => [220, 220, 0],
        "TrafficLight" => [250, 170, 30],
        "Terrain" => [152, 251, 152],
        "Sky" => [70, 130, 180],
        "Rider" => [255, 0, 0],
        "Truck" => [0, 0, 70],
        "Bus" => [0, 60, 100],
        "Train" => [0, 80, 100],
        "Motorcycle" => [0, 0, 230],
        "Bicycle" => [119, 11, 32],
        "Static" => [110, 190, 160],
        "Dynamic" => [170, 120, 50],
        "Water" => [45, 60, 150],
        "Ground" => [81, 0, 81],
        "Bridge" => [150, 100, 100],
        "RailTrack" => [230, 150, 140],
        "GuardRail" => [180, 165, 180],
        _ => [255, 0, 255],
    }
}

/// Logarithmic depth view: black at 1 m (and nearer), white at the 1000 m
/// far plane. (CARLA's own log view starts at 1 mm, which leaves a street
/// scene almost black.)
pub fn depth_gray(metres: f32) -> u8 {
    let v = (metres.max(1.0).ln() / 1000f32.ln()).clamp(0.0, 1.0);
    (v * 255.0 + 0.5) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_tag_has_a_palette_colour() {
        for tags in TagSet::ALL {
            for t in 0..tags.tag_count() {
                assert_ne!(tag_colour(tags, t), [255, 0, 255], "{tags} tag {t}");
            }
        }
        assert_eq!(depth_gray(1000.0), 255);
        assert!(depth_gray(5.0) < depth_gray(50.0));
    }
}
