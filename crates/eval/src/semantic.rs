//! Semantic segmentation metrics: a confusion matrix over pixels, per-class IoU, mIoU, pixel
//! accuracy, and the IoU of a union of classes against the rest.
//!
//! For `K` classes and pixels whose ground truth `t` is not the ignore id, `C[t][p]` counts the
//! pixels of truth `t` predicted as `p` (a prediction outside `0..K` counts as wrong for every
//! class: column `K`). Then, per class `c`,
//!
//! ```text
//! IoU_c = C[c][c] / (Σ_p C[c][p] + Σ_t C[t][c] − C[c][c])      (TP / (TP + FN + FP))
//! ```
//!
//! undefined when the class is neither in the truth nor in the prediction (0/0). mIoU is the
//! mean over the defined classes (the PASCAL VOC / Cityscapes convention: a class absent from a
//! data set's labels and never predicted does not count; one absent from the labels but
//! predicted counts with IoU 0), pixel accuracy `Σ_c C[c][c] / Σ C`.
//!
//! **A union against the rest** (e.g. the movable classes car + pedestrian + bicyclist): the
//! matrix collapsed to two classes, `S` and its complement, with
//! `IoU_S = Σ_{t∈S,p∈S} C / (Σ_{t∈S} C + Σ_{p∈S} C − Σ_{t∈S,p∈S} C)`, the same for the rest,
//! and their mean, the binary mIoU. A pixel of one movable class predicted as another counts as
//! right there: what dynamic-point filtering needs is "movable or not".

use serde::Serialize;

/// A confusion matrix over `classes` classes (rows: truth, columns: prediction, plus one
/// column for predictions outside `0..classes`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Confusion {
    classes: usize,
    /// Row-major `classes x (classes + 1)`.
    counts: Vec<u64>,
}

impl Confusion {
    /// An empty matrix for `classes` classes.
    pub fn new(classes: usize) -> Self {
        Self {
            classes,
            counts: vec![0; classes * (classes + 1)],
        }
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Counts one image: `truth` and `prediction` are class ids of the same pixels; a truth id
    /// equal to `ignore`, or outside `0..classes`, is skipped (callers check the ids first when
    /// such a value is an error). Panics never; extra pixels of the longer slice are ignored.
    pub fn add(&mut self, truth: &[u16], prediction: &[u16], ignore: u16) {
        let k = self.classes;
        for (&t, &p) in truth.iter().zip(prediction) {
            if t == ignore || usize::from(t) >= k {
                continue;
            }
            let col = usize::from(p).min(k);
            self.counts[usize::from(t) * (k + 1) + col] += 1;
        }
    }

    /// Adds another matrix of the same size (a no-op on a size mismatch is avoided by the
    /// caller; mismatched sizes add nothing and return false).
    pub fn merge(&mut self, other: &Confusion) -> bool {
        if other.classes != self.classes {
            return false;
        }
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        true
    }

    /// `C[t][p]`; `p == classes` is the out-of-range column.
    pub fn count(&self, truth: usize, prediction: usize) -> u64 {
        if truth >= self.classes || prediction > self.classes {
            return 0;
        }
        self.counts[truth * (self.classes + 1) + prediction]
    }

    /// Counted pixels.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Pixels of truth `c`.
    pub fn truth_pixels(&self, c: usize) -> u64 {
        (0..=self.classes).map(|p| self.count(c, p)).sum()
    }

    /// Pixels predicted as `c`.
    pub fn predicted_pixels(&self, c: usize) -> u64 {
        (0..self.classes).map(|t| self.count(t, c)).sum()
    }

    /// IoU of class `c`; `None` when it is neither in the truth nor predicted.
    pub fn iou(&self, c: usize) -> Option<f64> {
        let tp = self.count(c, c);
        let union = self.truth_pixels(c) + self.predicted_pixels(c) - tp;
        (union > 0).then(|| tp as f64 / union as f64)
    }

    /// Mean IoU over the classes whose IoU is defined; `None` when none is.
    pub fn miou(&self) -> Option<f64> {
        let v: Vec<f64> = (0..self.classes).filter_map(|c| self.iou(c)).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }

    /// Fraction of counted pixels predicted right; `None` without pixels.
    pub fn pixel_accuracy(&self) -> Option<f64> {
        let total = self.total();
        let right: u64 = (0..self.classes).map(|c| self.count(c, c)).sum();
        (total > 0).then(|| right as f64 / total as f64)
    }

    /// The matrix collapsed to `set` against the rest: `(IoU of the set, IoU of the rest)`,
    /// each `None` when undefined. Out-of-range predictions count as "rest".
    pub fn union_iou(&self, set: &[usize]) -> (Option<f64>, Option<f64>) {
        let inside = |c: usize| set.contains(&c);
        // [truth in set][prediction in set]
        let mut m = [[0u64; 2]; 2];
        for t in 0..self.classes {
            for p in 0..=self.classes {
                let pi = p < self.classes && inside(p);
                m[usize::from(inside(t))][usize::from(pi)] += self.count(t, p);
            }
        }
        let iou = |i: usize| {
            let tp = m[i][i];
            let union = m[i][0] + m[i][1] + m[0][i] + m[1][i] - tp;
            (union > 0).then(|| tp as f64 / union as f64)
        };
        (iou(1), iou(0))
    }
}

/// One class's line of a [`SemanticReport`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClassScore {
    /// Class id.
    pub id: usize,
    /// Class name.
    pub name: String,
    /// IoU; `null` when the class is neither in the labels nor predicted.
    pub iou: Option<f64>,
    /// Labelled pixels of the class.
    pub truth_pixels: u64,
    /// Pixels predicted as the class (labelled pixels only).
    pub predicted_pixels: u64,
}

/// The IoU of a union of classes against the rest.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct UnionScore {
    /// The classes of the union, by name.
    pub classes: Vec<String>,
    /// IoU of the union.
    pub iou: Option<f64>,
    /// IoU of the rest.
    pub rest_iou: Option<f64>,
    /// Mean of the two (binary mIoU).
    pub miou: Option<f64>,
}

/// A segmentation evaluation: per class, mean, pixel accuracy, a union.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SemanticReport {
    /// Images evaluated.
    pub images: usize,
    /// Labelled (non-ignored) pixels counted.
    pub pixels: u64,
    /// Per class.
    pub classes: Vec<ClassScore>,
    /// Mean IoU over the defined classes.
    pub miou: Option<f64>,
    /// Pixel accuracy.
    pub pixel_accuracy: Option<f64>,
    /// The union of the given classes against the rest (the movable classes).
    pub union: UnionScore,
}

impl SemanticReport {
    /// The report of a matrix over `images` images; `names[c]` names class `c` (missing names
    /// become `class c`); `union` lists the ids of the union.
    pub fn new(confusion: &Confusion, images: usize, names: &[String], union: &[usize]) -> Self {
        let name = |c: usize| {
            names
                .get(c)
                .cloned()
                .unwrap_or_else(|| format!("class {c}"))
        };
        let classes = (0..confusion.classes())
            .map(|c| ClassScore {
                id: c,
                name: name(c),
                iou: confusion.iou(c),
                truth_pixels: confusion.truth_pixels(c),
                predicted_pixels: confusion.predicted_pixels(c),
            })
            .collect();
        let (iou, rest_iou) = confusion.union_iou(union);
        let miou = match (iou, rest_iou) {
            (Some(a), Some(b)) => Some(0.5 * (a + b)),
            _ => None,
        };
        Self {
            images,
            pixels: confusion.total(),
            classes,
            miou: confusion.miou(),
            pixel_accuracy: confusion.pixel_accuracy(),
            union: UnionScore {
                classes: union.iter().map(|&c| name(c)).collect(),
                iou,
                rest_iou,
                miou,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_counts_false_positives_and_negatives() {
        // 3 classes, ignore 9. Truth / prediction pixel pairs:
        // class 0: 3 right, 1 predicted as 1; class 1: 2 right, 1 as 2; class 2: 1 right;
        // one ignored pixel predicted 0 (not counted); one prediction out of range (truth 2).
        let truth = [0, 0, 0, 0, 1, 1, 1, 2, 9, 2];
        let pred = [0, 0, 0, 1, 1, 1, 2, 2, 0, 7];
        let mut c = Confusion::new(3);
        c.add(&truth, &pred, 9);
        assert_eq!(c.total(), 9);
        assert_eq!(c.count(2, 3), 1);
        // class 0: TP 3, FN 1, FP 0 -> 3/4
        assert_eq!(c.iou(0), Some(0.75));
        // class 1: TP 2, FN 1, FP 1 -> 2/4
        assert_eq!(c.iou(1), Some(0.5));
        // class 2: TP 1, FN 1 (out of range), FP 1 -> 1/3
        assert!((c.iou(2).unwrap() - 1.0 / 3.0).abs() < 1e-12);
        let miou = (0.75 + 0.5 + 1.0 / 3.0) / 3.0;
        assert!((c.miou().unwrap() - miou).abs() < 1e-12);
        assert!((c.pixel_accuracy().unwrap() - 6.0 / 9.0).abs() < 1e-12);
    }

    #[test]
    fn absent_classes_do_not_count_unless_predicted() {
        let mut c = Confusion::new(4);
        c.add(&[0, 0, 1], &[0, 0, 1], 255);
        assert_eq!(c.iou(2), None);
        assert_eq!(c.miou(), Some(1.0));
        c.add(&[1], &[3], 255);
        assert_eq!(c.iou(3), Some(0.0));
        assert!((c.miou().unwrap() - (1.0 + 0.5 + 0.0) / 3.0).abs() < 1e-12);
    }

    #[test]
    fn a_union_treats_its_classes_as_one() {
        // Classes 0 (rest), 1 and 2 (the union). A 1 predicted as 2 is right for the union.
        let truth = [1, 2, 1, 0, 0, 0];
        let pred = [2, 2, 0, 0, 0, 1];
        let mut c = Confusion::new(3);
        c.add(&truth, &pred, 99);
        let (set, rest) = c.union_iou(&[1, 2]);
        // union: TP 2 (pixels 0, 1), FN 1 (pixel 2), FP 1 (pixel 5) -> 2/4
        assert_eq!(set, Some(0.5));
        // rest: TP 2 (pixels 3, 4), FN 1 (pixel 5), FP 1 (pixel 2) -> 2/4
        assert_eq!(rest, Some(0.5));
        let r = SemanticReport::new(&c, 1, &["a".into(), "b".into()], &[1, 2]);
        assert_eq!(
            r.union.classes,
            vec!["b".to_string(), "class 2".to_string()]
        );
        assert_eq!(r.union.miou, Some(0.5));
        assert_eq!(r.classes[1].truth_pixels, 2);
        assert_eq!(r.classes[1].predicted_pixels, 1);
    }

    #[test]
    fn merging_adds_counts() {
        let mut a = Confusion::new(2);
        a.add(&[0, 1], &[0, 0], 9);
        let mut b = Confusion::new(2);
        b.add(&[1], &[1], 9);
        assert!(a.merge(&b));
        assert_eq!(a.count(1, 1), 1);
        assert_eq!(a.total(), 3);
        assert!(!a.merge(&Confusion::new(3)));
    }
}
