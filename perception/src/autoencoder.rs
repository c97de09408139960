//! The learned channel codec: an autoencoder on the BEV map an agent shares
//! (level 0 of the pyramid encoder, C channels). The sender's half shrinks
//! the channels by the ratio (C -> C / ratio) so the payload is `ratio`
//! times smaller at the same dtype; the receiver's half restores C channels.
//! Trained with the rest of the model frozen.

use crate::layers::ConvBnRelu;
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Compression ratios the codec supports (channel reduction factors).
pub const RATIOS: [usize; 5] = [2, 4, 8, 16, 32];

#[derive(Debug, Clone)]
pub struct ChannelAutoencoder {
    pub channels: usize,
    pub ratio: usize,
    enc: ConvBnRelu,
    squeeze: candle_nn::Conv2d,
    expand: ConvBnRelu,
    dec: ConvBnRelu,
}

impl ChannelAutoencoder {
    pub fn new(channels: usize, ratio: usize, vb: VarBuilder) -> Result<ChannelAutoencoder> {
        if !RATIOS.contains(&ratio) || !channels.is_multiple_of(ratio) {
            candle_core::bail!(
                "autoencoder ratio {ratio}: must be one of {RATIOS:?} and divide the {channels} shared channels"
            );
        }
        let k = channels / ratio;
        Ok(ChannelAutoencoder {
            channels,
            ratio,
            enc: ConvBnRelu::new(channels, channels, 3, 1, vb.pp("enc"))?,
            squeeze: candle_nn::conv2d(channels, k, 1, Default::default(), vb.pp("squeeze"))?,
            expand: ConvBnRelu::new(k, channels, 1, 1, vb.pp("expand"))?,
            dec: ConvBnRelu::new(channels, channels, 3, 1, vb.pp("dec"))?,
        })
    }

    /// Channels on the wire.
    pub fn latent_channels(&self) -> usize {
        self.channels / self.ratio
    }

    /// Sender side: [B, C, H, W] -> [B, C / ratio, H, W].
    pub fn encode(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.squeeze.forward(&self.enc.forward_t(x, train)?)
    }

    /// Receiver side: [B, C / ratio, H, W] -> [B, C, H, W] (non-negative, like
    /// the ReLU features it replaces).
    pub fn decode(&self, z: &Tensor, train: bool) -> Result<Tensor> {
        self.dec.forward_t(&self.expand.forward_t(z, train)?, train)
    }

    /// Bytes of the latent of an [C, H, W] map at `bytes_per_value`.
    pub fn payload_bytes(&self, height: usize, width: usize, bytes_per_value: usize) -> usize {
        self.latent_channels() * height * width * bytes_per_value
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn shapes_and_bytes_follow_the_ratio() {
        let dev = Device::Cpu;
        for ratio in RATIOS {
            let vars = VarMap::new();
            let ae = ChannelAutoencoder::new(32, ratio, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap();
            let x = Tensor::rand(0f32, 1.0, (2, 32, 8, 16), &dev).unwrap();
            let z = ae.encode(&x, false).unwrap();
            assert_eq!(z.dims(), &[2, 32 / ratio, 8, 16]);
            let y = ae.decode(&z, false).unwrap();
            assert_eq!(y.dims(), x.dims());
            assert!(y.min_all().unwrap().to_scalar::<f32>().unwrap() >= 0.0);
            // 32 channels x 64 x 128 cells x 4 B = 1 MiB uncompressed.
            assert_eq!(ae.payload_bytes(64, 128, 4) * ratio, 32 * 64 * 128 * 4);
        }
        let vars = VarMap::new();
        let err = ChannelAutoencoder::new(32, 3, VarBuilder::from_varmap(&vars, DType::F32, &dev)).unwrap_err();
        assert!(err.to_string().contains("ratio 3"), "{err}");
    }
}
