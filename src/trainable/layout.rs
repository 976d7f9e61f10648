//! Where each named parameter sits in one flat vector: the optimiser's moments, the resume
//! file and the engine's gradient all use the layout of the net being trained, so that a
//! vector of another net is an error naming the parameter that differs.

use std::ops::Range;

use anyhow::{bail, ensure, Result};
use serde::{Deserialize, Serialize};

use super::Param;

/// One parameter's place in a flat vector.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Slot {
    /// Its name: `group.name` in a net's layout (`head.centroids`, `seq.0.qkv.weight`,
    /// `tail.conv_3.weight`).
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Where its values start.
    pub offset: usize,
}

impl Slot {
    /// How many values it holds.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Its range in the flat vector.
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// Named parameters in order, each at its offset.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Layout {
    slots: Vec<Slot>,
}

/// `4×3` for a shape.
fn shape_text(shape: &[usize]) -> String {
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    dims.join("×")
}

impl Layout {
    /// The layout of one layer's parameters.
    pub fn of(params: &[Param]) -> Layout {
        let mut out = Layout::default();
        for p in params {
            out.push(&p.name, &p.shape);
        }
        out
    }

    /// Adds a parameter at the end.
    pub fn push(&mut self, name: &str, shape: &[usize]) {
        let offset = self.len();
        self.slots.push(Slot {
            name: name.to_string(),
            shape: shape.to_vec(),
            offset,
        });
    }

    /// Adds every parameter of `other` at the end, each named `group.name`.
    pub fn append(&mut self, group: &str, other: &Layout) {
        for s in &other.slots {
            self.push(&format!("{group}.{}", s.name), &s.shape);
        }
    }

    /// The parameters, in order.
    pub fn slots(&self) -> &[Slot] {
        &self.slots
    }

    /// The total number of values.
    pub fn len(&self) -> usize {
        self.slots.last().map_or(0, |s| s.offset + s.len())
    }

    /// Whether there is no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The parameter named `name`.
    pub fn slot(&self, name: &str) -> Result<&Slot> {
        match self.slots.iter().find(|s| s.name == name) {
            Some(s) => Ok(s),
            None => bail!("no parameter {name} in {}", self.summary()),
        }
    }

    /// The range of group `group`'s values (`group.*`; empty at the end when it has none).
    pub fn group(&self, group: &str) -> Range<usize> {
        let prefix = format!("{group}.");
        let mut hits = self.slots.iter().filter(|s| s.name.starts_with(&prefix));
        match hits.next() {
            Some(first) => {
                let end = hits.next_back().unwrap_or(first);
                first.offset..end.offset + end.len()
            }
            None => self.len()..self.len(),
        }
    }

    /// Refuses a `values` vector (`what`: whose) that is not this layout's length.
    pub fn check_len(&self, values: &[f32], what: &str) -> Result<()> {
        ensure!(
            values.len() == self.len(),
            "{what} has {} values, but the parameters ({}) have {}",
            values.len(),
            self.summary(),
            self.len()
        );
        Ok(())
    }

    /// Refuses `other` (`what`: whose layout it is) unless it names the same parameters with
    /// the same shapes in the same order; the error names the first that differs.
    pub fn expect_same(&self, other: &Layout, what: &str) -> Result<()> {
        for (i, (a, b)) in self.slots.iter().zip(&other.slots).enumerate() {
            ensure!(
                a.name == b.name,
                "{what}: parameter {i} is {} there, {} here",
                b.name,
                a.name
            );
            ensure!(
                a.shape == b.shape,
                "{what}: parameter {} is {} there, {} here",
                a.name,
                shape_text(&b.shape),
                shape_text(&a.shape)
            );
        }
        let (n, m) = (self.slots.len(), other.slots.len());
        if n != m {
            let (longer, side) = if n > m {
                (self, "here, not there")
            } else {
                (other, "there, not here")
            };
            bail!(
                "{what}: parameter {} is {side} ({m} parameters there, {n} here)",
                longer.slots[n.min(m)].name
            );
        }
        Ok(())
    }

    /// `head: 2 tensors (24 values), seq: …` for messages.
    fn summary(&self) -> String {
        if self.slots.is_empty() {
            return "none".into();
        }
        let mut groups: Vec<(&str, usize, usize)> = Vec::new();
        for s in &self.slots {
            let g = s.name.split('.').next().unwrap_or("");
            match groups.last_mut() {
                Some(last) if last.0 == g => {
                    last.1 += 1;
                    last.2 += s.len();
                }
                _ => groups.push((g, 1, s.len())),
            }
        }
        let parts: Vec<String> = groups
            .iter()
            .map(|(g, n, v)| format!("{g}: {n} tensors, {v} values"))
            .collect();
        parts.join("; ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn net() -> Layout {
        let (a, b) = ([0.0f32; 6], [0.0f32; 2]);
        let head = Layout::of(&[Param::new("w", &[2, 3], &a), Param::new("b", &[2], &b)]);
        let mut l = Layout::default();
        l.append("head", &head);
        l.push("tail.k", &[4]);
        l
    }

    #[test]
    fn offsets_groups_and_names() {
        let l = net();
        assert_eq!(l.len(), 12);
        assert_eq!(l.slot("head.b").unwrap().range(), 6..8);
        assert_eq!(l.group("head"), 0..8);
        assert_eq!(l.group("tail"), 8..12);
        assert_eq!(l.group("seq"), 12..12);
        let e = l.slot("head.c").unwrap_err().to_string();
        assert!(
            e.contains("no parameter head.c") && e.contains("head: 2 tensors"),
            "{e}"
        );
        let e = l
            .check_len(&[0.0; 5], "the resume file")
            .unwrap_err()
            .to_string();
        assert!(e.contains("has 5 values") && e.contains("have 12"), "{e}");
    }

    #[test]
    fn a_different_layout_is_named_by_its_first_difference() {
        let l = net();
        assert!(l.expect_same(&net(), "x").is_ok());
        let mut shaped = Layout::default();
        shaped.push("head.w", &[3, 2]);
        let e = l.expect_same(&shaped, "the state").unwrap_err().to_string();
        assert_eq!(e, "the state: parameter head.w is 3×2 there, 2×3 here");
        let mut renamed = net();
        renamed.slots[1].name = "head.bias".into();
        let e = l.expect_same(&renamed, "s").unwrap_err().to_string();
        assert!(
            e.contains("parameter 1 is head.bias there, head.b here"),
            "{e}"
        );
        let mut longer = net();
        longer.push("tail.z", &[1]);
        let e = l.expect_same(&longer, "s").unwrap_err().to_string();
        assert!(e.contains("tail.z is there, not here"), "{e}");
        let e = longer.expect_same(&l, "s").unwrap_err().to_string();
        assert!(e.contains("tail.z is here, not there"), "{e}");
    }
}
