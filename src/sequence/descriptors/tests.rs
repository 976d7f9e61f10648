use super::*;
use crate::aggregate::NetVlad;
use crate::model::Backbone;
use crate::query::{ModelRef, PipelineConfig};
use crate::rng::Rng;

fn map(seed: u64, hw: (usize, usize)) -> FeatureMap {
    let mut r = Rng::new(seed);
    let n = 6 * hw.0 * hw.1;
    FeatureMap::new(
        6,
        hw.0,
        hw.1,
        (0..n).map(|_| r.range_f32(-1.0, 1.0)).collect(),
    )
    .unwrap()
}

/// A pipeline around a fitted NetVLAD, with a backbone that is never run.
fn pipeline(agg: Aggregator) -> Pipeline {
    struct Never(crate::model::Preprocess);
    impl Backbone for Never {
        fn preprocess(&self) -> &crate::model::Preprocess {
            &self.0
        }
        fn run(&self, _: &[f32], _: usize) -> Result<Vec<BackboneOutput>> {
            bail!("not run in this test")
        }
        fn name(&self) -> &str {
            "never"
        }
        fn runtime(&self) -> crate::model::runtime::RuntimeKind {
            crate::model::runtime::RuntimeKind::Tract
        }
        fn threads(&self) -> crate::model::runtime::Threads {
            Default::default()
        }
    }
    let card = ModelCard {
        name: "none".into(),
        preprocess: Default::default(),
        output: OutputKind::FeatureMap,
        channels: None,
        stride: None,
        provenance: None,
        weights_sha256: None,
        transformer: None,
    };
    Pipeline::new(
        PipelineConfig {
            model: ModelRef {
                path: "none".into(),
                sha256: String::new(),
                card,
            },
            aggregator: Some(agg),
            pca: None,
        },
        std::sync::Arc::new(Never(Default::default())),
        Default::default(),
    )
}

fn vlad() -> NetVlad {
    let maps: Vec<_> = (0..4).map(|s| map(s, (3, 4))).collect();
    NetVlad::fit_maps(&maps, 4, 20, 1000, 1, 1.0).unwrap()
}

#[test]
fn seqvlad_is_netvlad_over_all_locations_and_order_free_to_the_bit() {
    let v = vlad();
    let p = pipeline(Aggregator::Netvlad(v.clone()));
    let frames: Vec<FrameData> = (10..13).map(|s| FrameData::Map(map(s, (3, 4)))).collect();
    let refs: Vec<&FrameData> = frames.iter().collect();
    let d = sequence_descriptor(&p, SeqAggregator::Seqvlad, None, &refs).unwrap();
    assert_eq!(d.len(), 4 * 6);
    // Same as NetVLAD's forward on the concatenated locations (up to float order).
    let FrameData::Map(m0) = &frames[0] else {
        unreachable!()
    };
    let direct = v
        .forward(
            &concat_maps(
                &refs
                    .iter()
                    .map(|f| match f {
                        FrameData::Map(m) => m,
                        _ => unreachable!(),
                    })
                    .collect::<Vec<_>>(),
            )
            .unwrap(),
        )
        .unwrap();
    d.iter()
        .zip(&direct)
        .for_each(|(a, b)| assert!((a - b).abs() < 1e-5));
    // F = 1 is NetVLAD, bit for bit.
    let one = sequence_descriptor(&p, SeqAggregator::Seqvlad, None, &refs[..1]).unwrap();
    assert_eq!(one, v.forward(m0).unwrap());
    // Reversed and shuffled: identical bits.
    let rev: Vec<&FrameData> = refs.iter().rev().copied().collect();
    let shuf = vec![refs[1], refs[2], refs[0]];
    assert_eq!(
        sequence_descriptor(&p, SeqAggregator::Seqvlad, None, &rev).unwrap(),
        d
    );
    assert_eq!(
        sequence_descriptor(&p, SeqAggregator::Seqvlad, None, &shuf).unwrap(),
        d
    );
    // Frames of another size still work (fixed K·C output).
    let big = FrameData::Map(map(20, (5, 2)));
    let mixed = sequence_descriptor(&p, SeqAggregator::Seqvlad, None, &[refs[0], &big]).unwrap();
    assert_eq!(mixed.len(), 24);
}

#[test]
fn cat_keeps_order_and_mean_does_not() {
    let p = pipeline(Aggregator::Mac(crate::aggregate::Mac {
        l2: crate::aggregate::L2Mode::None,
    }));
    let mut frames = Vec::new();
    for s in 0..3u64 {
        let mut v: Vec<f32> = (0..4)
            .map(|i| (i as f32 + 1.0) * (s as f32 + 1.0) + s as f32)
            .collect();
        l2_normalize(&mut v);
        frames.push(FrameData::Descriptor(v));
    }
    let refs: Vec<&FrameData> = frames.iter().collect();
    let rev: Vec<&FrameData> = refs.iter().rev().copied().collect();
    let cat = sequence_descriptor(&p, SeqAggregator::Cat, None, &refs).unwrap();
    assert_eq!(cat.len(), 12);
    let n: f32 = cat.iter().map(|x| x * x).sum();
    assert!((n - 1.0).abs() < 1e-5);
    assert_ne!(
        sequence_descriptor(&p, SeqAggregator::Cat, None, &rev).unwrap(),
        cat
    );
    let mean = sequence_descriptor(&p, SeqAggregator::Mean, None, &refs).unwrap();
    assert_eq!(mean.len(), 4);
    let mr = sequence_descriptor(&p, SeqAggregator::Mean, None, &rev).unwrap();
    mean.iter()
        .zip(&mr)
        .for_each(|(a, b)| assert!((a - b).abs() < 1e-6));
    // seqvlad on a non-NetVLAD pipeline is refused with the reason.
    let e = check_pipeline(&p, SeqAggregator::Seqvlad)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--aggregator netvlad"), "{e}");
}
