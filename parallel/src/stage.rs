//! The ZeRO stage of a run (DeepSpeed's `zero_optimization.stage`): what is partitioned over the ranks.
//! A leaf of the crate: the optimizer's partitioning and the plan both read it.

/// A ZeRO stage: what is partitioned over the ranks (each stage adds to the one before).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub enum ZeroStage {
    /// 0: everything replicated; gradients all-reduced.
    #[default]
    Replicated,
    /// 1: the optimizer state (master weights, moments).
    OptimizerState,
    /// 2: and the gradients (reduce-scattered instead of all-reduced).
    Gradients,
    /// 3: and the frozen layer weights, each layer gathered for its turn.
    Weights,
}

impl ZeroStage {
    /// The stage of DeepSpeed's `zero_optimization.stage`, 0 to 3.
    pub fn from_number(n: u8) -> Option<ZeroStage> {
        [ZeroStage::Replicated, ZeroStage::OptimizerState, ZeroStage::Gradients, ZeroStage::Weights].get(n as usize).copied()
    }

    pub fn number(self) -> u8 {
        self as u8
    }

    pub fn partitions_optimizer(self) -> bool {
        self >= ZeroStage::OptimizerState
    }

    pub fn reduce_scatters(self) -> bool {
        self >= ZeroStage::Gradients
    }

    pub fn partitions_weights(self) -> bool {
        self == ZeroStage::Weights
    }
}

/// Written as DeepSpeed writes it: the number.
impl serde::Serialize for ZeroStage {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_u8(self.number())
    }
}

impl<'de> serde::Deserialize<'de> for ZeroStage {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let v = <u8 as serde::Deserialize>::deserialize(d)?;
        ZeroStage::from_number(v).ok_or_else(|| serde::de::Error::custom(format!("ZeRO stage {v}: expected 0, 1, 2 or 3")))
    }
}

impl std::fmt::Display for ZeroStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ZeRO-{}", self.number())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_number_as_deepspeed_and_add_up() {
        for n in 0..4u8 {
            let s = ZeroStage::from_number(n).unwrap();
            assert_eq!(s.number(), n);
            assert_eq!((s.partitions_optimizer(), s.reduce_scatters(), s.partitions_weights()), (n >= 1, n >= 2, n == 3), "{s}");
        }
        assert_eq!(ZeroStage::from_number(4), None);
    }
}
