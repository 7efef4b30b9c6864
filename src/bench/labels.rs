//! A small deterministic label placer for the bench's plots: each label goes to the first of a
//! fixed list of places around its point (right, left, above, below, then the diagonals) that
//! lies inside the plot area and covers no marker, no obstacle (a legend) and no label placed
//! before it. When none is free, farther rings of the same places are tried, then a scan of the
//! whole area nearest first; a label away from its point gets a leader line. Labels are placed
//! in the order given, so the same input gives the same picture.
//!
//! Coordinates are pixels, x to the right and y down, as plotters' backends use them.

/// A pixel rectangle, half-open: `x0 <= x < x1`, `y0 <= y < y1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x0: i32,
    pub y0: i32,
    pub x1: i32,
    pub y1: i32,
}

impl Rect {
    /// The rectangle of `size` whose top-left corner is `(x, y)`.
    pub fn at(x: i32, y: i32, (w, h): (i32, i32)) -> Rect {
        Rect {
            x0: x,
            y0: y,
            x1: x + w,
            y1: y + h,
        }
    }

    /// The square of half-side `r` around `(x, y)` (a round marker's bounding box).
    pub fn around((x, y): (i32, i32), r: i32) -> Rect {
        Rect {
            x0: x - r,
            y0: y - r,
            x1: x + r + 1,
            y1: y + r + 1,
        }
    }

    /// Whether the two share a pixel.
    pub fn intersects(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }

    /// Whether `inner` lies wholly inside this rectangle.
    pub fn contains(&self, inner: &Rect) -> bool {
        self.x0 <= inner.x0 && inner.x1 <= self.x1 && self.y0 <= inner.y0 && inner.y1 <= self.y1
    }

    /// The point of this rectangle nearest to `p` (where a leader line ends).
    pub fn nearest(&self, (x, y): (i32, i32)) -> (i32, i32) {
        (x.clamp(self.x0, self.x1 - 1), y.clamp(self.y0, self.y1 - 1))
    }

    fn centre(&self) -> (i32, i32) {
        ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)
    }
}

/// One label to place: the point it names and the size of its box in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Label {
    pub anchor: (i32, i32),
    pub size: (u32, u32),
}

/// Where a label went; `leader` when it is away from its point and needs a line to it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placed {
    pub rect: Rect,
    pub leader: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// Every place in the area is taken or too small.
    #[error("label {index} ({w}x{h} px) has no free place in the plot area")]
    NoRoom { index: usize, w: u32, h: u32 },
}

/// What the labels must stay inside of and keep clear of.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The plot area: every label box lies inside it.
    pub area: Rect,
    /// Markers (every point's, its own included) and other obstacles (a legend).
    pub obstacles: Vec<Rect>,
    /// Half-side of a marker: the first ring of places starts beyond it.
    pub marker: i32,
    /// Pixels between a marker and its label.
    pub gap: i32,
}

/// Rings of places tried around a point before the scan of the whole area.
const RINGS: i32 = 4;

/// Places every label; see the module's documentation for the order of the places tried.
pub fn place(labels: &[Label], layout: &Layout) -> Result<Vec<Placed>, LabelError> {
    let mut placed: Vec<Placed> = Vec::with_capacity(labels.len());
    for (index, label) in labels.iter().enumerate() {
        let free = |r: &Rect| {
            layout.area.contains(r)
                && !layout.obstacles.iter().any(|o| o.intersects(r))
                && !placed.iter().any(|p| p.rect.intersects(r))
        };
        let near = (0..=RINGS)
            .flat_map(|ring| candidates(label, layout, ring).map(move |r| (r, ring > 0)))
            .find(|(r, _)| free(r));
        let found = near.or_else(|| scan(label, layout, &free).map(|r| (r, true)));
        let (rect, leader) = found.ok_or(LabelError::NoRoom {
            index,
            w: label.size.0,
            h: label.size.1,
        })?;
        placed.push(Placed { rect, leader });
    }
    Ok(placed)
}

/// The eight places of one ring around the label's point: right, left, above, below, then
/// upper right, lower right, upper left, lower left. Ring 0 touches the marker (plus the gap);
/// each further ring is one label height farther out.
fn candidates(label: &Label, layout: &Layout, ring: i32) -> impl Iterator<Item = Rect> {
    let (x, y) = label.anchor;
    let (w, h) = (label.size.0 as i32, label.size.1 as i32);
    let d = layout.marker + layout.gap + ring * (h + layout.gap);
    let places = [
        (x + d, y - h / 2),
        (x - d - w, y - h / 2),
        (x - w / 2, y - d - h),
        (x - w / 2, y + d),
        (x + d, y - d - h),
        (x + d, y + d),
        (x - d - w, y - d - h),
        (x - d - w, y + d),
    ];
    places
        .into_iter()
        .map(move |(px, py)| Rect::at(px, py, (w, h)))
}

/// The free place of the whole area nearest to the label's point, on a grid of half a label
/// height (ties: the first in raster order, so the result is deterministic).
fn scan(label: &Label, layout: &Layout, free: &dyn Fn(&Rect) -> bool) -> Option<Rect> {
    let (w, h) = (label.size.0 as i32, label.size.1 as i32);
    let step = (h / 2).max(1) as usize;
    let a = layout.area;
    let (ax, ay) = label.anchor;
    let ys = (a.y0..=a.y1 - h).step_by(step);
    let mut best: Option<(i64, Rect)> = None;
    for y in ys {
        for x in (a.x0..=a.x1 - w).step_by(step) {
            let r = Rect::at(x, y, (w, h));
            let (cx, cy) = r.centre();
            let d2 = i64::from(cx - ax).pow(2) + i64::from(cy - ay).pow(2);
            if best.is_none_or(|(b, _)| d2 < b) && free(&r) {
                best = Some((d2, r));
            }
        }
    }
    best.map(|(_, r)| r)
}

#[cfg(test)]
mod tests {
    use super::*;

    const AREA: Rect = Rect {
        x0: 0,
        y0: 0,
        x1: 400,
        y1: 300,
    };

    fn layout(anchors: &[(i32, i32)]) -> Layout {
        Layout {
            area: AREA,
            obstacles: anchors.iter().map(|&a| Rect::around(a, 5)).collect(),
            marker: 5,
            gap: 3,
        }
    }

    /// A crowded set: a tight cluster (as the accuracy plot's fast settings are), points on
    /// every edge and in the corners, and two points at the same pixel.
    fn crowded() -> Vec<Label> {
        let mut anchors = Vec::new();
        for i in 0..12 {
            anchors.push((150 + (i % 4) * 9, 120 + (i / 4) * 7));
        }
        anchors.extend([
            (2, 2),
            (398, 2),
            (2, 298),
            (398, 298),
            (399, 150),
            (200, 299),
        ]);
        anchors.extend([(300, 60), (300, 60), (60, 240)]);
        anchors
            .into_iter()
            .enumerate()
            .map(|(i, anchor)| Label {
                anchor,
                size: (60 + (i as u32 % 3) * 25, 14),
            })
            .collect()
    }

    fn anchors(labels: &[Label]) -> Vec<(i32, i32)> {
        labels.iter().map(|l| l.anchor).collect()
    }

    #[test]
    fn crowded_labels_never_overlap_and_stay_inside_the_area() {
        let labels = crowded();
        let lay = layout(&anchors(&labels));
        let placed = place(&labels, &lay).unwrap();
        assert_eq!(placed.len(), labels.len());
        for (i, a) in placed.iter().enumerate() {
            assert!(
                AREA.contains(&a.rect),
                "label {i} at {:?} leaves the area",
                a.rect
            );
            let (w, h) = labels[i].size;
            assert_eq!(
                (a.rect.x1 - a.rect.x0, a.rect.y1 - a.rect.y0),
                (w as i32, h as i32)
            );
            for (j, b) in placed.iter().enumerate().skip(i + 1) {
                assert!(!a.rect.intersects(&b.rect), "labels {i} and {j} overlap");
            }
            for (j, m) in lay.obstacles.iter().enumerate() {
                assert!(!a.rect.intersects(m), "label {i} covers marker {j}");
            }
        }
        // The cluster is too tight for every label to sit beside its point.
        assert!(placed.iter().any(|p| p.leader));
    }

    #[test]
    fn a_lone_point_gets_its_label_on_the_right_and_at_the_right_edge_on_the_left() {
        let labels = [
            Label {
                anchor: (100, 100),
                size: (80, 14),
            },
            Label {
                anchor: (395, 200),
                size: (80, 14),
            },
        ];
        let placed = place(&labels, &layout(&anchors(&labels))).unwrap();
        assert_eq!(placed[0].rect, Rect::at(108, 93, (80, 14)));
        assert_eq!(placed[1].rect, Rect::at(395 - 8 - 80, 193, (80, 14)));
        assert!(!placed[0].leader && !placed[1].leader);
    }

    #[test]
    fn the_same_input_gives_the_same_places() {
        let labels = crowded();
        let lay = layout(&anchors(&labels));
        assert_eq!(place(&labels, &lay).unwrap(), place(&labels, &lay).unwrap());
    }

    #[test]
    fn a_legend_is_kept_clear_and_a_label_too_big_for_the_area_is_an_error() {
        let labels = [Label {
            anchor: (100, 100),
            size: (80, 14),
        }];
        let mut lay = layout(&anchors(&labels));
        let legend = Rect::at(105, 80, (120, 40));
        lay.obstacles.push(legend);
        let placed = place(&labels, &lay).unwrap();
        assert!(!placed[0].rect.intersects(&legend));
        assert_eq!(placed[0].rect, Rect::at(100 - 8 - 80, 93, (80, 14)));

        let wide = [Label {
            anchor: (100, 100),
            size: (500, 14),
        }];
        let e = place(&wide, &layout(&anchors(&wide))).unwrap_err();
        assert_eq!(
            e.to_string(),
            "label 0 (500x14 px) has no free place in the plot area"
        );
    }
}
