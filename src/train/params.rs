//! A trainable head's parameters as named tensors in a fixed order: the one layout the
//! optimiser's flat vector, the resume file and the engine's variables share.
//!
//! NetVLAD `[assignment (K×C), centroids (K×C)]`; GeM `[p, fc.weight, fc.bias]`; CRN
//! NetVLAD's then each context filter's `[weight, bias]` (the 1×1 fusion stays fixed, as
//! the benchmark freezes it); RRM `[ln1, fc1, fc2, ln2]`, each `[weight, bias]`.

use anyhow::{bail, ensure, Result};

use crate::aggregate::Aggregator;

/// One parameter tensor of a head.
pub struct Param<'a> {
    /// Its name in the head (for errors and tests).
    pub name: &'static str,
    /// Its shape (row-major values).
    pub shape: Vec<usize>,
    /// Its values.
    pub values: &'a [f32],
}

/// Refuses a head that cannot be trained.
pub fn check_trainable(head: &Aggregator) -> Result<()> {
    match head {
        Aggregator::Netvlad(_) | Aggregator::Gem { .. } | Aggregator::Crn(_) => Ok(()),
        Aggregator::Rrm(_) => Ok(()),
        other => bail!(
            "{} has no parameters to train: train netvlad, crn, rrm or gem",
            other.name()
        ),
    }
}

/// The head's parameter tensors, in layout order (empty for heads without parameters).
pub fn parts(head: &Aggregator) -> Vec<Param<'_>> {
    let p = |name, shape: &[usize], values| Param {
        name,
        shape: shape.to_vec(),
        values,
    };
    match head {
        Aggregator::Netvlad(v) => {
            let kc = [v.clusters, v.channels];
            vec![
                p("assignment", &kc, &v.assignment),
                p("centroids", &kc, &v.centroids),
            ]
        }
        Aggregator::Gem { p: gem_p, fc, .. } => {
            let mut out = vec![p("p", &[1], std::slice::from_ref(gem_p))];
            if let Some(fc) = fc {
                out.push(p("fc.weight", &[fc.out_dim, fc.in_dim], &fc.weight));
                out.push(p("fc.bias", &[fc.out_dim], &fc.bias));
            }
            out
        }
        Aggregator::Crn(crn) => {
            let v = &crn.vlad;
            let kc = [v.clusters, v.channels];
            let mut out = vec![
                p("assignment", &kc, &v.assignment),
                p("centroids", &kc, &v.centroids),
            ];
            for f in &crn.filters {
                let k = f.kernel;
                let shape = [f.out_channels, f.in_channels, k, k];
                out.push(p("filter.weight", &shape, &f.weight));
                out.push(p("filter.bias", &[f.out_channels], &f.bias));
            }
            out
        }
        Aggregator::Rrm(r) => {
            let c = r.channels();
            vec![
                p("ln1.weight", &[c], &r.ln1.weight),
                p("ln1.bias", &[c], &r.ln1.bias),
                p("fc1.weight", &[c, c], &r.fc1.weight),
                p("fc1.bias", &[c], &r.fc1.bias),
                p("fc2.weight", &[c, c], &r.fc2.weight),
                p("fc2.bias", &[c], &r.fc2.bias),
                p("ln2.weight", &[c], &r.ln2.weight),
                p("ln2.bias", &[c], &r.ln2.bias),
            ]
        }
        _ => Vec::new(),
    }
}

fn parts_mut(head: &mut Aggregator) -> Vec<&mut [f32]> {
    match head {
        Aggregator::Netvlad(v) => vec![&mut v.assignment, &mut v.centroids],
        Aggregator::Gem { p, fc, .. } => {
            let mut out: Vec<&mut [f32]> = vec![std::slice::from_mut(p)];
            if let Some(fc) = fc {
                out.push(&mut fc.weight);
                out.push(&mut fc.bias);
            }
            out
        }
        Aggregator::Crn(crn) => {
            let v = &mut crn.vlad;
            let mut out: Vec<&mut [f32]> = vec![&mut v.assignment, &mut v.centroids];
            for f in &mut crn.filters {
                out.push(&mut f.weight);
                out.push(&mut f.bias);
            }
            out
        }
        Aggregator::Rrm(r) => vec![
            &mut r.ln1.weight,
            &mut r.ln1.bias,
            &mut r.fc1.weight,
            &mut r.fc1.bias,
            &mut r.fc2.weight,
            &mut r.fc2.bias,
            &mut r.ln2.weight,
            &mut r.ln2.bias,
        ],
        _ => Vec::new(),
    }
}

/// The head's parameters as one vector.
pub fn params(head: &Aggregator) -> Vec<f32> {
    parts(head).iter().flat_map(|p| p.values).copied().collect()
}

/// Writes `values` (laid out as [`params`]) back into the head.
pub fn set_params(head: &mut Aggregator, values: &[f32]) -> Result<()> {
    let n = params(head).len();
    ensure!(
        values.len() == n,
        "{} parameters given for a head of {n}",
        values.len()
    );
    let mut rest = values;
    for part in parts_mut(head) {
        let (now, later) = rest.split_at(part.len());
        part.copy_from_slice(now);
        rest = later;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::aggregate::{L2Mode, Linear};

    #[test]
    fn params_round_trip_and_untrainable_heads_are_refused() {
        let mut head = Aggregator::Gem {
            p: 3.0,
            l2: L2Mode::BeforePool,
            fc: Some(Linear::init(3, 2, 1).unwrap()),
        };
        let mut p = params(&head);
        assert_eq!(p.len(), 1 + 6 + 2);
        let shapes: Vec<_> = parts(&head).into_iter().map(|p| p.shape).collect();
        assert_eq!(shapes, [vec![1], vec![2, 3], vec![2]]);
        p[0] = 4.0;
        p[8] = -1.0;
        set_params(&mut head, &p).unwrap();
        assert_eq!(params(&head), p);
        assert!(set_params(&mut head, &p[1..]).is_err());
        let e = check_trainable(&Aggregator::Mac { l2: L2Mode::None }).unwrap_err();
        assert!(e.to_string().contains("no parameters to train"), "{e}");
    }
}
