//! Pad layouts: AprilTag bundles on a square pad.
//!
//! The pad frame has its origin at the pad's centre on its surface, x towards the
//! rover's front, y to its right, z down (at rover heading 0 it is NED). A tag's `size_m`
//! is the edge of its black square, the AprilTag convention; tag36h11 adds a one-cell
//! white quiet zone around it, so its printed square is `size_m * 10 / 8`. A tag with
//! `yaw_deg = 0` is printed with the top of its image towards pad +x and its right
//! towards pad +y, so a camera looking down with image-up forward sees it upright.

use std::path::Path;

use nalgebra::{Rotation2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{invalid, load_toml, parse_toml, Result};

/// The tag families the rig can render and the agent detect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum TagFamily {
    Tag36h11,
}

impl TagFamily {
    /// Cells across the black square and across the whole tag with its quiet zone.
    pub fn cells(self) -> (u32, u32) {
        match self {
            TagFamily::Tag36h11 => (8, 10),
        }
    }

    /// How many distinct ids the family has.
    pub fn ids(self) -> u32 {
        match self {
            TagFamily::Tag36h11 => 587,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PadLayout {
    pub name: String,
    pub family: TagFamily,
    /// Side of the square pad, metres.
    #[schemars(range(min = 0, max = 20))]
    pub size_m: f64,
    pub bundles: Vec<Bundle>,
}

/// Tags measured together: a bundle's pose comes from all its tags' corners at once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Bundle {
    pub name: String,
    /// Heights of a level camera above the pad centre (the fixture camera) between
    /// which every tag of the bundle is in view and detectable: the layout's promise.
    #[schemars(range(min = 0, max = 1000))]
    pub visible_from_m: f64,
    #[schemars(range(min = 0, max = 1000))]
    pub visible_to_m: f64,
    pub tags: Vec<TagPlacement>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TagPlacement {
    pub id: u32,
    /// Edge of the black square, metres.
    #[schemars(range(min = 0, max = 20))]
    pub size_m: f64,
    /// Centre in the pad frame, metres.
    #[schemars(range(min = -10, max = 10))]
    pub x_m: f64,
    #[schemars(range(min = -10, max = 10))]
    pub y_m: f64,
    #[serde(default)]
    #[schemars(range(min = -360, max = 360))]
    pub yaw_deg: f64,
}

impl TagPlacement {
    /// A point of the tag given in its own image axes (u right, v down, metres from its
    /// centre), in the pad frame.
    pub fn point_in_pad(&self, u_m: f64, v_m: f64) -> Vector3<f64> {
        let pad_from_tag = Rotation2::new(self.yaw_deg.to_radians());
        // Image right is pad +y, image down is pad -x.
        let p = pad_from_tag * Vector2::new(-v_m, u_m);
        Vector3::new(self.x_m + p.x, self.y_m + p.y, 0.0)
    }

    /// The black square's corners in the pad frame, in AprilTag's order: the tag
    /// image's bottom-left, bottom-right, top-right, top-left (counter-clockwise as
    /// seen in an image of the upright tag).
    pub fn corners_in_pad(&self) -> [Vector3<f64>; 4] {
        let h = self.size_m / 2.0;
        [
            self.point_in_pad(-h, h),
            self.point_in_pad(h, h),
            self.point_in_pad(h, -h),
            self.point_in_pad(-h, -h),
        ]
    }

    /// Half the side of the tag with its quiet zone.
    pub fn outer_half_m(&self, family: TagFamily) -> f64 {
        let (inner, outer) = family.cells();
        self.size_m * outer as f64 / inner as f64 / 2.0
    }

    /// The corners of the tag with its quiet zone, in the pad frame.
    pub fn outer_corners_in_pad(&self, family: TagFamily) -> [Vector2<f64>; 4] {
        let h = self.outer_half_m(family);
        [(-h, h), (h, h), (h, -h), (-h, -h)].map(|(u, v)| self.point_in_pad(u, v).xy())
    }
}

impl PadLayout {
    pub fn load(path: &Path) -> Result<Self> {
        let layout: PadLayout = load_toml(path)?;
        layout.validate(path)?;
        Ok(layout)
    }

    /// As `load`, from the text of the file at `path` (already read).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let layout: PadLayout = parse_toml(text, path)?;
        layout.validate(path)?;
        Ok(layout)
    }

    pub fn tags(&self) -> impl Iterator<Item = (&Bundle, &TagPlacement)> {
        self.bundles.iter().flat_map(|b| b.tags.iter().map(move |t| (b, t)))
    }

    pub fn tag(&self, id: u32) -> Option<(&Bundle, &TagPlacement)> {
        self.tags().find(|(_, t)| t.id == id)
    }

    /// Rejects what a printer or a detector could not honour: duplicate ids, ids the
    /// family lacks, tags off the pad, overlapping tags or quiet zones.
    pub fn validate(&self, file: &Path) -> Result<()> {
        if !(self.size_m.is_finite() && self.size_m > 0.0 && self.size_m <= 20.0) {
            return Err(invalid(file, "size_m", "a pad size above 0 m, at most 20 m"));
        }
        if self.bundles.is_empty() {
            return Err(invalid(file, "bundles", "at least one bundle"));
        }
        let mut seen = std::collections::BTreeMap::new();
        let half_pad = self.size_m / 2.0 + 1e-9;
        let placed: Vec<(String, &TagPlacement)> = self
            .bundles
            .iter()
            .enumerate()
            .flat_map(|(bi, b)| b.tags.iter().enumerate().map(move |(ti, t)| (format!("bundles[{bi}].tags[{ti}]"), t)))
            .collect();
        for (bi, b) in self.bundles.iter().enumerate() {
            if b.tags.is_empty() {
                return Err(invalid(file, format!("bundles[{bi}].tags"), "at least one tag"));
            }
            if !(b.visible_to_m > 0.0 && b.visible_from_m >= b.visible_to_m && b.visible_from_m <= 1000.0) {
                return Err(invalid(file, format!("bundles[{bi}].visible_from_m"), "heights with 1000 m >= visible_from_m >= visible_to_m > 0"));
            }
        }
        for (at, t) in &placed {
            if t.id >= self.family.ids() {
                return Err(invalid(file, format!("{at}.id"), format!("an id below {} for {:?}", self.family.ids(), self.family)));
            }
            if let Some(other) = seen.insert(t.id, at.clone()) {
                return Err(invalid(file, format!("{at}.id"), format!("an id not used already (id {} is also at {other})", t.id)));
            }
            if !(t.size_m.is_finite() && t.size_m > 0.0) {
                return Err(invalid(file, format!("{at}.size_m"), "a tag size above 0 m"));
            }
            if !(t.yaw_deg.is_finite() && t.yaw_deg.abs() <= 360.0) {
                return Err(invalid(file, format!("{at}.yaw_deg"), "an angle within +-360 degrees"));
            }
            if ![t.x_m, t.y_m].iter().all(|v| v.is_finite()) {
                return Err(invalid(file, format!("{at}.x_m"), "finite x_m and y_m"));
            }
            for c in t.outer_corners_in_pad(self.family) {
                if c.x.abs() > half_pad || c.y.abs() > half_pad {
                    return Err(invalid(
                        file,
                        at.clone(),
                        format!("the tag and its quiet zone on the {} m pad (a corner is at {:.3}, {:.3})", self.size_m, c.x, c.y),
                    ));
                }
            }
        }
        for (i, (at_a, a)) in placed.iter().enumerate() {
            for (at_b, b) in &placed[i + 1..] {
                if squares_overlap(&a.outer_corners_in_pad(self.family), &b.outer_corners_in_pad(self.family)) {
                    return Err(invalid(
                        file,
                        at_b.clone(),
                        format!("a tag whose quiet zone clears every other tag's (it overlaps {at_a}, id {})", a.id),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Separating-axis test for two convex quadrilaterals; touching edges do not overlap.
fn squares_overlap(a: &[Vector2<f64>; 4], b: &[Vector2<f64>; 4]) -> bool {
    const EPS: f64 = 1e-9;
    for poly in [a, b] {
        for i in 0..4 {
            let edge = poly[(i + 1) % 4] - poly[i];
            let axis = Vector2::new(-edge.y, edge.x);
            let project = |p: &[Vector2<f64>; 4]| {
                p.iter().map(|q| axis.dot(q)).fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)))
            };
            let (a_lo, a_hi) = project(a);
            let (b_lo, b_hi) = project(b);
            if a_hi <= b_lo + EPS * axis.norm() || b_hi <= a_lo + EPS * axis.norm() {
                return false;
            }
        }
    }
    true
}

pub fn schema() -> serde_json::Value {
    serde_json::to_value(schemars::schema_for!(PadLayout)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(tags: Vec<TagPlacement>) -> PadLayout {
        PadLayout {
            name: "t".into(),
            family: TagFamily::Tag36h11,
            size_m: 0.8,
            bundles: vec![Bundle { name: "b".into(), visible_from_m: 2.0, visible_to_m: 1.0, tags }],
        }
    }

    fn tag(id: u32, size: f64, x: f64, y: f64) -> TagPlacement {
        TagPlacement { id, size_m: size, x_m: x, y_m: y, yaw_deg: 0.0 }
    }

    #[test]
    fn corners_follow_apriltag_order_on_an_upright_tag() {
        let c = tag(0, 0.2, 0.0, 0.0).corners_in_pad();
        // Bottom-left of the image is pad (-x, -y).
        assert!((c[0] - Vector3::new(-0.1, -0.1, 0.0)).norm() < 1e-12);
        assert!((c[1] - Vector3::new(-0.1, 0.1, 0.0)).norm() < 1e-12);
        assert!((c[2] - Vector3::new(0.1, 0.1, 0.0)).norm() < 1e-12);
        assert!((c[3] - Vector3::new(0.1, -0.1, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn validation_names_the_problem() {
        let f = Path::new("pad.toml");
        let err = layout(vec![tag(1, 0.1, 0.0, 0.0), tag(1, 0.1, 0.3, 0.0)]).validate(f).unwrap_err().to_string();
        assert!(err.contains("bundles[0].tags[1].id") && err.contains("also at"), "{err}");
        let err = layout(vec![tag(1, 0.1, 0.0, 0.0), tag(2, 0.1, 0.1, 0.0)]).validate(f).unwrap_err().to_string();
        assert!(err.contains("overlaps"), "{err}");
        let err = layout(vec![tag(1, 0.3, 0.3, 0.0)]).validate(f).unwrap_err().to_string();
        assert!(err.contains("quiet zone on the 0.8 m pad"), "{err}");
        let err = layout(vec![tag(600, 0.1, 0.0, 0.0)]).validate(f).unwrap_err().to_string();
        assert!(err.contains("below 587"), "{err}");
        // Quiet zones may touch.
        layout(vec![tag(1, 0.08, 0.0, 0.0), tag(2, 0.08, 0.1, 0.0)]).validate(f).unwrap();
    }
}
