//! Names, the JSON form, every kind's examples, pooling outputs and error messages.
use super::pooling::tests::random_map;
use super::*;

fn err_of<T: std::fmt::Debug>(r: Result<T>) -> String {
    format!("{:#}", r.unwrap_err())
}

fn spec(kind: AggregatorKind) -> AggregatorSpec {
    let (clusters, sample_size) = (2, 20);
    AggregatorSpec {
        kind,
        clusters,
        sample_size,
        ..Default::default()
    }
}

#[test]
fn every_kind_has_examples_and_the_trainable_ones_are_listed() {
    for &kind in AggregatorKind::ALL {
        let heads = Aggregator::examples(kind, 5);
        assert!(!heads.is_empty(), "{kind}: no example head");
        for mut head in heads {
            assert_eq!(head.kind(), kind);
            assert_eq!(
                head.is_trainable(),
                AggregatorKind::TRAINABLE.contains(&kind),
                "{kind}: AggregatorKind::TRAINABLE disagrees with its parameters"
            );
            crate::trainable::checks::params_round_trip(&mut head);
        }
    }
}

#[test]
fn l2_normalize_and_names() {
    let (mut v, mut z) = ([3.0, 4.0], [0.0; 3]);
    l2_normalize(&mut v);
    l2_normalize(&mut z);
    assert_eq!((v, z), ([0.6, 0.8], [0.0; 3]));
    assert_eq!("after_pool".parse::<L2Mode>().unwrap(), L2Mode::AfterPool);
    let e = "after".parse::<L2Mode>().unwrap_err().to_string();
    assert!(
        e.contains("'after'") && e.contains("before_pool, after_pool, none"),
        "{e}"
    );
    assert_eq!("rmac".parse::<AggregatorKind>(), Ok(AggregatorKind::Rmac));
    let e = "vlad".parse::<AggregatorKind>().unwrap_err().to_string();
    assert!(
        e.contains("'vlad'") && e.contains("gem, mac, spoc, rmac, netvlad"),
        "{e}"
    );
}

#[test]
fn aggregator_json_is_tagged_and_round_trips() {
    let a = spec(AggregatorKind::Gem).build(&[]).unwrap();
    let json = serde_json::to_string(&a).unwrap();
    assert_eq!(json, r#"{"kind":"gem","p":3.0,"l2":"before_pool"}"#);
    assert_eq!(serde_json::from_str::<Aggregator>(&json).unwrap(), a);
    assert_eq!(a.label(), "gem(p=3,l2=before_pool)");
    let maps: Vec<_> = (0..3).map(|s| random_map(4, 3, 3, s)).collect();
    assert!(spec(AggregatorKind::Netvlad).needs_training());
    let v = spec(AggregatorKind::Netvlad).build(&maps).unwrap();
    let json = serde_json::to_string(&v).unwrap();
    assert!(json.starts_with(r#"{"kind":"netvlad","#), "{json}");
    assert_eq!(serde_json::from_str::<Aggregator>(&json).unwrap(), v);
    assert_eq!((v.label().as_str(), v.output_dim(4)), ("netvlad(k=2)", 8));
    assert_eq!(v.aggregate(&maps[0]).unwrap().len(), 8);
}

#[test]
fn every_pooling_outputs_a_unit_vector_of_output_dim() {
    let map = random_map(6, 3, 5, 9);
    for kind in ["gem", "mac", "spoc", "rmac"] {
        for &l2 in L2Mode::ALL {
            let s = AggregatorSpec {
                l2,
                ..spec(kind.parse().unwrap())
            };
            assert!(!s.needs_training());
            let a = s.build(&[]).unwrap();
            let v = a.aggregate(&map).unwrap();
            assert_eq!(v.len(), a.output_dim(6));
            let norm: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-5, "{}: {norm}", a.label());
        }
    }
}

#[test]
fn error_paths_name_their_cause() {
    let gem = |gem_p| {
        AggregatorSpec {
            gem_p,
            ..spec(AggregatorKind::Gem)
        }
        .build(&[])
    };
    assert!(err_of(gem(0.0)).contains("GeM p must be finite and > 0, got 0"));
    assert!(err_of(gem(f32::NAN)).contains("GeM p"));
    let vlad = spec(AggregatorKind::Netvlad);
    assert!(err_of(vlad.build(&[])).contains("training feature maps"));
    let zero = AggregatorSpec {
        clusters: 0,
        ..vlad.clone()
    };
    assert!(err_of(zero.build(&[random_map(2, 2, 2, 1)])).contains("clusters >= 1"));
    let mixed = [random_map(2, 2, 2, 1), random_map(3, 2, 2, 1)];
    assert!(err_of(vlad.build(&mixed)).contains("disagree on channels: 3 vs 2"));
    let empty = FeatureMap::new(2, 0, 3, vec![]).unwrap();
    assert!(err_of(vlad.build(std::slice::from_ref(&empty))).contains("empty"));
    let mac = Aggregator::Mac(Mac { l2: L2Mode::None });
    assert!(err_of(mac.aggregate(&empty)).contains("empty"));
    let bad = FeatureMap {
        data: vec![0.0; 3],
        ..random_map(2, 2, 2, 0)
    };
    assert!(err_of(mac.aggregate(&bad)).contains("has 3 values, expected 2×2×2"));
    let fitted = vlad.build(&[random_map(2, 4, 4, 1)]).unwrap();
    let e = err_of(fitted.aggregate(&random_map(3, 4, 4, 1)));
    assert!(e.contains("3 channels but NetVLAD was fitted on 2"), "{e}");
}
