//! The real tag36h11 bitmaps, from the AprilTag library's own family tables.

use vision_contract::pad::TagFamily;

/// A tag's bitmap with its quiet zone: `cells` x `cells`, row-major from the top-left,
/// true for white.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TagBitmap {
    pub cells: usize,
    pub white: Vec<bool>,
}

/// Renders tag `id` of `family` exactly as the AprilTag library prints it.
pub fn bitmap(family: TagFamily, id: u32) -> Option<TagBitmap> {
    match family {
        TagFamily::Tag36h11 => {}
    }
    // SAFETY: the family is created and destroyed here; `apriltag_to_image` returns a
    // fresh image we read within its bounds and destroy.
    unsafe {
        let fam = apriltag_sys::tag36h11_create();
        if fam.is_null() {
            return None;
        }
        let result = if id < (*fam).ncodes {
            let im = apriltag_sys::apriltag_to_image(fam, id as i32);
            if im.is_null() {
                None
            } else {
                let w = (*im).width as usize;
                let h = (*im).height as usize;
                let stride = (*im).stride as usize;
                let mut white = Vec::with_capacity(w * h);
                for y in 0..h {
                    for x in 0..w {
                        white.push(*(*im).buf.add(y * stride + x) > 127);
                    }
                }
                apriltag_sys::image_u8_destroy(im);
                (w == h).then_some(TagBitmap { cells: w, white })
            }
        } else {
            None
        };
        apriltag_sys::tag36h11_destroy(fam);
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tag36h11_has_a_white_quiet_zone_and_a_black_border() {
        let b = bitmap(TagFamily::Tag36h11, 0).unwrap();
        assert_eq!(b.cells, 10);
        let at = |x: usize, y: usize| b.white[y * 10 + x];
        for i in 0..10 {
            assert!(at(i, 0) && at(i, 9) && at(0, i) && at(9, i), "quiet zone");
        }
        for i in 1..9 {
            assert!(!at(i, 1) && !at(i, 8) && !at(1, i) && !at(8, i), "black border");
        }
        assert_ne!(bitmap(TagFamily::Tag36h11, 1).unwrap(), b);
        assert!(bitmap(TagFamily::Tag36h11, 587).is_none());
    }
}
