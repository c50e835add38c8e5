//! The policy blob: what actors and servers load, one byte string.
//!
//! Layout (little-endian):
//!
//! | bytes | content |
//! | --- | --- |
//! | 8 | magic `FZNPOLCY` |
//! | 4 | format version ([`BLOB_FORMAT_VERSION`]) |
//! | 4 | header length H |
//! | H | header, JSON ([`PolicyHeader`]: preset, input encoding, dimensions, policy version, normaliser) |
//! | 8 | weights length W |
//! | W | actor weights, a burnpack record |
//! | 4 | CRC-32 of everything above |
//!
//! Decoding checks every length, the magic, the version, the checksum and the header's
//! consistency before any weight is touched, so a truncated, corrupt or foreign blob is a
//! [`PolicyError`], never a panic.

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;
use serde::{Deserialize, Serialize};

use crate::Device;
use crate::encoding::Encoding;
use crate::error::PolicyError;
use crate::net::{Actor, flat_parameters};
use crate::normalizer::ObsNormalizer;
use crate::preset::Preset;
use crate::prior::Prior;

/// The magic that starts every blob.
pub const MAGIC: &[u8; 8] = b"FZNPOLCY";
/// The blob format this build writes and reads.
pub const BLOB_FORMAT_VERSION: u32 = 1;
const MAX_HEADER: usize = 1 << 20;

/// Everything about a policy except its weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyHeader {
    /// Network preset.
    pub preset: Preset,
    /// How the network's input features are computed from the state; absent in blobs
    /// written before encodings existed, which are `raw`.
    #[serde(default)]
    pub encoding: Encoding,
    /// The controller whose action the network's output is added to ([`Prior`]); absent
    /// in blobs without one, and in every blob written before priors existed.
    #[serde(default, skip_serializing_if = "Prior::is_none")]
    pub prior: Prior,
    /// The share of the prior's action (ΔVx, ΔWz) that is added; absent when it is the
    /// whole action ([`crate::prior::FULL_GAIN`]), as in every blob written before gains
    /// existed.
    #[serde(
        default = "full_gain",
        skip_serializing_if = "crate::prior::is_full_gain"
    )]
    pub prior_gain: [f32; 2],
    /// The revision of the prior's controller the network was trained with
    /// ([`crate::prior::PRIOR_REVISION`]); absent when it is the first, as in every blob
    /// written before revisions existed.
    #[serde(
        default = "first_revision",
        skip_serializing_if = "crate::prior::is_first_revision"
    )]
    pub prior_revision: u32,
    /// State length (11 for fuzzynav's state S(k)); the network reads
    /// [`PolicyHeader::input_dim`] features computed from it.
    pub obs_dim: usize,
    /// Action length (2).
    pub action_dim: usize,
    /// Policy version: the learner's update counter.
    pub version: u64,
    /// The normaliser of the encoded features the weights were trained with.
    pub normalizer: ObsNormalizer,
}

fn first_revision() -> u32 {
    crate::prior::FIRST_REVISION
}

fn full_gain() -> [f32; 2] {
    crate::prior::FULL_GAIN
}

impl PolicyHeader {
    /// The network's input width: the encoded features of one state.
    pub fn input_dim(&self) -> usize {
        self.encoding.width(self.obs_dim)
    }

    /// Parameters of the actor the header describes (weights and biases of every layer and
    /// the log-std); `None` when the count overflows.
    pub fn actor_parameters(&self) -> Option<usize> {
        let (mut fan_in, mut total) = (self.input_dim(), 0usize);
        for &width in self.preset.hidden.iter().chain([&self.action_dim]) {
            total = total.checked_add(fan_in.checked_mul(width)?.checked_add(width)?)?;
            fan_in = width;
        }
        total.checked_add(self.action_dim)
    }
}

/// A decoded blob: header plus the burnpack bytes of the actor.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyBlob {
    /// Header.
    pub header: PolicyHeader,
    /// The actor's weights (burnpack).
    pub weights: Vec<u8>,
}

fn corrupt(msg: impl Into<String>) -> PolicyError {
    PolicyError::Corrupt(msg.into())
}

fn take<'a>(bytes: &mut &'a [u8], n: usize, what: &str) -> Result<&'a [u8], PolicyError> {
    if bytes.len() < n {
        return Err(corrupt(format!(
            "truncated in the {what} (need {n} bytes, {} left)",
            bytes.len()
        )));
    }
    let (head, tail) = bytes.split_at(n);
    *bytes = tail;
    Ok(head)
}

impl PolicyBlob {
    /// Captures `actor`'s weights with `header`.
    pub fn new(actor: &Actor, header: PolicyHeader) -> Result<Self, PolicyError> {
        let weights = actor
            .clone()
            .into_record()
            .into_bytes()
            .map_err(|e| PolicyError::Record(e.to_string()))?;
        Ok(Self {
            header,
            weights: weights.to_vec(),
        })
    }

    /// The encoded blob.
    pub fn encode(&self) -> Vec<u8> {
        let header = serde_json::to_vec(&self.header).expect("the header always serialises");
        let mut out = Vec::with_capacity(28 + header.len() + self.weights.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&BLOB_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&(self.weights.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.weights);
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Decodes and checks a blob (see the module doc); the weights are checked when loaded.
    pub fn decode(bytes: &[u8]) -> Result<Self, PolicyError> {
        if bytes.len() < 28 {
            return Err(corrupt(format!(
                "{} bytes is too short for a policy blob",
                bytes.len()
            )));
        }
        let (body, crc) = bytes.split_at(bytes.len() - 4);
        let mut rest = body;
        if take(&mut rest, 8, "magic")? != MAGIC {
            return Err(corrupt("not a fuzzynav policy blob (bad magic)"));
        }
        let version = u32::from_le_bytes(
            take(&mut rest, 4, "format version")?
                .try_into()
                .expect("4 bytes"),
        );
        if version != BLOB_FORMAT_VERSION {
            return Err(corrupt(format!(
                "format version {version}; this build reads version {BLOB_FORMAT_VERSION}"
            )));
        }
        if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(corrupt("checksum mismatch (the blob is damaged)"));
        }
        let h_len = u32::from_le_bytes(
            take(&mut rest, 4, "header length")?
                .try_into()
                .expect("4 bytes"),
        ) as usize;
        if h_len > MAX_HEADER {
            return Err(corrupt(format!(
                "header of {h_len} bytes exceeds {MAX_HEADER}"
            )));
        }
        let header: PolicyHeader = serde_json::from_slice(take(&mut rest, h_len, "header")?)
            .map_err(|e| corrupt(format!("header: {e}")))?;
        let w_len = u64::from_le_bytes(
            take(&mut rest, 8, "weights length")?
                .try_into()
                .expect("8 bytes"),
        );
        let weights = take(
            &mut rest,
            usize::try_from(w_len).map_err(|_| corrupt("weights length overflows"))?,
            "weights",
        )?;
        if !rest.is_empty() {
            return Err(corrupt(format!("{} trailing bytes", rest.len())));
        }
        let h = &header;
        if h.obs_dim == 0 || h.action_dim == 0 || h.preset.hidden.is_empty() {
            return Err(PolicyError::Shape("empty dimensions in the header".into()));
        }
        h.encoding.check(h.obs_dim)?;
        h.prior.check(h.obs_dim, h.action_dim)?;
        crate::prior::check_gain(h.prior_gain)?;
        crate::prior::check_revision(h.prior_revision)?;
        // Before anything is allocated for it: the network the header describes must fit
        // in the weights that came with it (4 bytes a parameter, and burnpack's framing),
        // so a hostile header cannot make a loader build a network of any size.
        let params = h.actor_parameters().filter(|&p| p <= weights.len() / 4);
        if params.is_none() {
            return Err(PolicyError::Shape(format!(
                "the header describes a network ({} inputs, hidden {:?}, {} actions) larger \
                 than the {} bytes of weights",
                h.input_dim(),
                h.preset.hidden,
                h.action_dim,
                weights.len()
            )));
        }
        if h.normalizer.stats.dim() != h.input_dim()
            || h.normalizer.stats.var.len() != h.input_dim()
            || !h.normalizer.is_valid()
        {
            return Err(PolicyError::Shape(format!(
                "normaliser does not fit the {} features of the `{}` encoding or is not finite",
                h.input_dim(),
                h.encoding
            )));
        }
        Ok(Self {
            header,
            weights: weights.to_vec(),
        })
    }

    /// Builds the actor the blob describes and loads its weights.
    pub fn actor(&self, device: &Device) -> Result<Actor, PolicyError> {
        let h = &self.header;
        let actor = Actor::zeroed(&h.preset, h.input_dim(), h.action_dim, device);
        self.load_into(actor)
    }

    /// Loads the weights into an existing actor, which must have the blob's shape; refuses
    /// weights that are not all finite (a damaged or hostile blob), which would act NaN.
    pub fn load_into(&self, actor: Actor) -> Result<Actor, PolicyError> {
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(self.weights.clone()))
            .map_err(|e| PolicyError::Record(e.to_string()))?;
        let actor = actor
            .try_load_record(record)
            .map_err(|e| PolicyError::Shape(e.to_string()))?;
        if let Some(i) = flat_parameters(&actor).iter().position(|w| !w.is_finite()) {
            return Err(PolicyError::Corrupt(format!(
                "weight {i} of the actor is not finite"
            )));
        }
        Ok(actor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Tensor, TensorData};

    fn header(preset: Preset, version: u64) -> PolicyHeader {
        let mut normalizer = ObsNormalizer::new(11);
        normalizer
            .stats
            .update(&(0..110).map(|i| i as f32 * 0.01).collect::<Vec<_>>());
        PolicyHeader {
            preset,
            encoding: Encoding::Raw,
            prior: Prior::None,
            prior_gain: crate::prior::FULL_GAIN,
            prior_revision: crate::prior::PRIOR_REVISION,
            obs_dim: 11,
            action_dim: 2,
            version,
            normalizer,
        }
    }

    fn means(actor: &Actor, dev: &Device) -> Vec<f32> {
        let obs: Vec<f32> = (0..33).map(|i| (i as f32 * 0.37).sin()).collect();
        actor
            .forward(Tensor::from_data(TensorData::new(obs, [3, 11]), dev))
            .into_data()
            .try_to_vec()
            .unwrap()
    }

    #[test]
    fn round_trip_keeps_weights_normaliser_and_version() {
        let dev = Device::default();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 42, &dev);
        let blob = PolicyBlob::new(&actor, header(Preset::cpu(), 7)).unwrap();
        let bytes = blob.encode();
        let back = PolicyBlob::decode(&bytes).unwrap();
        assert_eq!(back.header, blob.header);
        assert!(
            back.weights == blob.weights,
            "weights differ after the round trip"
        );
        let loaded = back.actor(&dev).unwrap();
        assert_eq!(means(&loaded, &dev), means(&actor, &dev));
        let ls: Vec<f32> = loaded.log_std().into_data().try_to_vec().unwrap();
        assert_eq!(ls, vec![0.0, 0.0]);
        assert_eq!(back.header.version, 7);
    }

    #[test]
    fn corrupt_truncated_and_foreign_blobs_are_errors() {
        let dev = Device::default();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 1, &dev);
        let bytes = PolicyBlob::new(&actor, header(Preset::cpu(), 1))
            .unwrap()
            .encode();
        for cut in [0, 5, 27, 40, bytes.len() / 2, bytes.len() - 1] {
            assert!(
                PolicyBlob::decode(&bytes[..cut]).is_err(),
                "truncated at {cut}"
            );
        }
        let mut flipped = bytes.clone();
        flipped[bytes.len() / 2] ^= 0x40;
        assert!(
            PolicyBlob::decode(&flipped)
                .unwrap_err()
                .to_string()
                .contains("checksum")
        );
        let mut magic = bytes.clone();
        magic[0] = b'X';
        assert!(
            PolicyBlob::decode(&magic)
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
        let mut version = bytes.clone();
        version[8] = 9;
        assert!(
            PolicyBlob::decode(&version)
                .unwrap_err()
                .to_string()
                .contains("format version 9")
        );
    }

    #[test]
    fn a_blob_of_another_shape_does_not_load() {
        let dev = Device::default();
        let small = Actor::new(&Preset::cpu(), 11, 2, 1, &dev);
        let blob = PolicyBlob::new(&small, header(Preset::cpu(), 1)).unwrap();
        let other = Actor::new(&"32,32".parse().unwrap(), 11, 2, 1, &dev);
        assert!(matches!(blob.load_into(other), Err(PolicyError::Shape(_))));
        // A header that lies about the preset fails the same way when the actor is built.
        let mut lying = blob.clone();
        lying.header.preset = "128".parse().unwrap();
        assert!(lying.actor(&dev).is_err());
    }

    /// A blob whose header JSON is `header`, framed and checksummed as `encode` does.
    #[test]
    fn a_blob_with_a_non_finite_weight_does_not_load() {
        struct Poison;
        impl burn::module::ModuleMapper for Poison {
            fn map_float<const D: usize>(
                &mut self,
                param: burn::module::Param<Tensor<D>>,
            ) -> burn::module::Param<Tensor<D>> {
                param.map(|t| t.add_scalar(f32::NAN))
            }
        }
        let dev = Device::default();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 1, &dev).map(&mut Poison);
        let bytes = PolicyBlob::new(&actor, header(Preset::cpu(), 1))
            .unwrap()
            .encode();
        let blob = PolicyBlob::decode(&bytes).unwrap();
        let err = blob.actor(&dev).unwrap_err();
        assert!(
            matches!(&err, PolicyError::Corrupt(m) if m.contains("not finite")),
            "{err}"
        );
    }

    fn frame(header: &serde_json::Value, weights: &[u8]) -> Vec<u8> {
        let header = serde_json::to_vec(header).unwrap();
        let mut out = MAGIC.to_vec();
        out.extend_from_slice(&BLOB_FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&(weights.len() as u64).to_le_bytes());
        out.extend_from_slice(weights);
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    #[test]
    fn a_blob_from_before_encodings_loads_as_raw() {
        let dev = Device::default();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 3, &dev);
        let blob = PolicyBlob::new(&actor, header(Preset::cpu(), 4)).unwrap();
        let mut json = serde_json::to_value(&blob.header).unwrap();
        json.as_object_mut().unwrap().remove("encoding");
        let old = PolicyBlob::decode(&frame(&json, &blob.weights)).unwrap();
        assert_eq!(old.header.encoding, Encoding::Raw);
        assert_eq!(means(&old.actor(&dev).unwrap(), &dev), means(&actor, &dev));
    }

    #[test]
    fn the_prior_travels_in_the_header_and_a_blob_without_one_does_not_name_it() {
        let dev = Device::default();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 3, &dev);
        let plain = PolicyBlob::new(&actor, header(Preset::cpu(), 4)).unwrap();
        let json = serde_json::to_value(&plain.header).unwrap();
        assert!(json.get("prior").is_none(), "{json}");
        assert!(json.get("prior_gain").is_none(), "{json}");
        assert_eq!(
            PolicyBlob::decode(&plain.encode()).unwrap().header.prior,
            Prior::None
        );
        let mut h = header(Preset::cpu(), 4);
        h.prior = Prior::Baseline;
        h.prior_gain = [0.5, 0.25];
        let with = PolicyBlob::new(&actor, h).unwrap();
        let back = PolicyBlob::decode(&with.encode()).unwrap();
        assert_eq!(back.header.prior, Prior::Baseline);
        assert_eq!(back.header.prior_gain, [0.5, 0.25]);
        let mut json = serde_json::to_value(&with.header).unwrap();
        // A blob from before gains existed added the controller's whole action.
        json.as_object_mut().unwrap().remove("prior_gain");
        let old = PolicyBlob::decode(&frame(&json, &with.weights)).unwrap();
        assert_eq!(old.header.prior_gain, crate::prior::FULL_GAIN);
        json["prior_gain"] = serde_json::json!([0.5, 7.0]);
        let e = PolicyBlob::decode(&frame(&json, &with.weights)).unwrap_err();
        assert!(e.to_string().contains("prior gain [0.5, 7.0]"), "{e}");
        json["prior"] = "oracle".into();
        let e = PolicyBlob::decode(&frame(&json, &with.weights)).unwrap_err();
        assert!(e.to_string().contains("oracle"), "{e}");
        // A blob from before revisions existed keeps the first revision of its controller;
        // one from a newer build is refused by name.
        let mut json = serde_json::to_value(&with.header).unwrap();
        assert_eq!(json["prior_revision"], crate::prior::PRIOR_REVISION);
        json.as_object_mut().unwrap().remove("prior_revision");
        let old = PolicyBlob::decode(&frame(&json, &with.weights)).unwrap();
        assert_eq!(old.header.prior_revision, crate::prior::FIRST_REVISION);
        json["prior_revision"] = (crate::prior::PRIOR_REVISION + 1).into();
        let e = PolicyBlob::decode(&frame(&json, &with.weights)).unwrap_err();
        let newer = format!("prior revision {}", crate::prior::PRIOR_REVISION + 1);
        assert!(e.to_string().contains(&newer), "{e}");
    }

    #[test]
    fn the_activation_travels_in_the_header_and_an_old_blob_loads_as_relu() {
        let dev = Device::default();
        let tanh = Preset {
            activation: crate::Activation::Tanh,
            ..Preset::cpu()
        };
        let actor = Actor::new(&tanh, 11, 2, 3, &dev);
        let blob = PolicyBlob::new(&actor, header(tanh.clone(), 4)).unwrap();
        let back = PolicyBlob::decode(&blob.encode()).unwrap();
        assert_eq!(back.header.preset, tanh);
        assert_eq!(means(&back.actor(&dev).unwrap(), &dev), means(&actor, &dev));
        // The same weights read through ReLU give other actions: the header decides.
        let relu = Actor::new(&Preset::cpu(), 11, 2, 3, &dev);
        assert_ne!(means(&relu, &dev), means(&actor, &dev));
        let mut json = serde_json::to_value(&blob.header).unwrap();
        json["preset"].as_object_mut().unwrap().remove("activation");
        let old = PolicyBlob::decode(&frame(&json, &blob.weights)).unwrap();
        assert_eq!(old.header.preset.activation, crate::Activation::Relu);
    }

    #[test]
    fn an_egocentric_blob_reads_its_features_and_refuses_a_state_sized_normaliser() {
        let dev = Device::default();
        let width = Encoding::Egocentric.width(11);
        let actor = Actor::new(&Preset::cpu(), width, 2, 5, &dev);
        let mut h = header(Preset::cpu(), 2);
        h.encoding = Encoding::Egocentric;
        h.normalizer = ObsNormalizer::new(width);
        let blob = PolicyBlob::new(&actor, h.clone()).unwrap();
        let back = PolicyBlob::decode(&blob.encode()).unwrap();
        assert_eq!(back.header.input_dim(), 15);
        let obs = Tensor::<2>::from_data(TensorData::new(vec![0.25f32; 30], [2, 15]), &dev);
        let want: Vec<f32> = actor.forward(obs.clone()).into_data().try_to_vec().unwrap();
        let got: Vec<f32> = back
            .actor(&dev)
            .unwrap()
            .forward(obs)
            .into_data()
            .try_to_vec()
            .unwrap();
        assert_eq!(got, want);
        // The normaliser of the raw state does not fit the encoded features.
        h.normalizer = ObsNormalizer::new(11);
        let bad = PolicyBlob::new(&actor, h).unwrap().encode();
        let err = PolicyBlob::decode(&bad).unwrap_err().to_string();
        assert!(err.contains("egocentric"), "{err}");
    }

    #[test]
    fn a_header_describing_a_network_larger_than_its_weights_is_refused_before_allocation() {
        let dev = Device::default();
        let actor = Actor::new(&Preset::cpu(), 11, 2, 1, &dev);
        let good = PolicyBlob::new(&actor, header(Preset::cpu(), 3)).unwrap();
        assert_eq!(
            good.header.actor_parameters(),
            Some(11 * 64 + 64 + 64 * 64 + 64 + 64 * 2 + 2 + 2)
        );
        PolicyBlob::decode(&good.encode()).unwrap();
        for hidden in [vec![1 << 30], vec![64; 16], vec![usize::MAX, 2]] {
            let mut h = good.header.clone();
            h.preset.hidden = hidden.clone();
            let hostile = PolicyBlob {
                header: h,
                weights: good.weights.clone(),
            };
            let e = PolicyBlob::decode(&hostile.encode())
                .unwrap_err()
                .to_string();
            assert!(e.contains("larger than"), "{hidden:?}: {e}");
        }
        let mut h = good.header.clone();
        h.action_dim = 1 << 40;
        let hostile = PolicyBlob {
            header: h,
            weights: good.weights.clone(),
        };
        assert!(PolicyBlob::decode(&hostile.encode()).is_err());
    }
}
