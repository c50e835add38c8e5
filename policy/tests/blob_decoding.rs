//! Property tests of the policy-blob decoder, which reads what checkpoints, `serve
//! --checkpoint` and any learner hand it: arbitrary bytes, and a valid blob with any byte
//! changed or cut short, load or give an error — never a panic, and never a policy that acts
//! non-finite.

use proptest::collection::vec;
use proptest::prelude::*;

use policy::{
    Actor, Device, Encoding, LoadedPolicy, ObsNormalizer, PolicyBlob, PolicyHeader, Preset,
};

/// A valid blob of a small network.
fn blob() -> Vec<u8> {
    let device = Device::default();
    let preset: Preset = "8".parse().unwrap();
    let actor = Actor::new(&preset, 11, 2, 7, &device);
    let header = PolicyHeader {
        preset,
        encoding: Encoding::Raw,
        prior: policy::Prior::None,
        prior_gain: policy::prior::FULL_GAIN,
        prior_revision: policy::prior::PRIOR_REVISION,
        obs_dim: 11,
        action_dim: 2,
        version: 3,
        normalizer: ObsNormalizer::new(11),
    };
    PolicyBlob::new(&actor, header).unwrap().encode()
}

fn load(bytes: &[u8]) {
    let device = Device::default();
    if let Ok(policy) = LoadedPolicy::from_blob(bytes, 11, 2, &device) {
        let means = policy.means(&[0.5; 11], &device);
        assert!(means.iter().all(|m| m.is_finite()), "{means:?}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_bytes_never_panic_the_blob_decoder(bytes in vec(any::<u8>(), 0..4096)) {
        let _ = PolicyBlob::decode(&bytes);
        load(&bytes);
    }

    #[test]
    fn a_blob_with_a_byte_changed_or_cut_short_loads_or_errs(
        at in any::<prop::sample::Index>(),
        byte in any::<u8>(),
        cut in any::<bool>(),
    ) {
        let mut bytes = blob();
        let i = at.index(bytes.len());
        if cut {
            bytes.truncate(i);
        } else {
            bytes[i] = byte;
        }
        load(&bytes);
    }
}
