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

/// What the decoder's last layer outputs (a weight file's `codec_decoder`
/// metadata; files without it were trained with [`DecoderOutput::Relu`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DecoderOutput {
    /// Non-negative (ReLU after the last batch norm): cannot reconstruct
    /// ptp's shared map, whose RG-Attn residuals can be negative. Files
    /// written before the fix.
    Relu,
    /// The last batch norm's output, any sign (every codec trained since).
    #[default]
    Linear,
}

impl DecoderOutput {
    /// The weight-file metadata key.
    pub const METADATA_KEY: &'static str = "codec_decoder";

    pub fn name(self) -> &'static str {
        match self {
            DecoderOutput::Relu => "relu",
            DecoderOutput::Linear => "linear",
        }
    }

    pub fn parse(s: &str) -> Option<DecoderOutput> {
        [DecoderOutput::Relu, DecoderOutput::Linear]
            .into_iter()
            .find(|o| o.name() == s)
    }
}

#[derive(Debug, Clone)]
pub struct ChannelAutoencoder {
    pub channels: usize,
    pub ratio: usize,
    pub output: DecoderOutput,
    enc: ConvBnRelu,
    squeeze: candle_nn::Conv2d,
    expand: ConvBnRelu,
    dec: ConvBnRelu,
}

impl ChannelAutoencoder {
    pub fn new(channels: usize, ratio: usize, output: DecoderOutput, vb: VarBuilder) -> Result<ChannelAutoencoder> {
        if !RATIOS.contains(&ratio) || !channels.is_multiple_of(ratio) {
            candle_core::bail!(
                "autoencoder ratio {ratio}: must be one of {RATIOS:?} and divide the {channels} shared channels"
            );
        }
        let k = channels / ratio;
        Ok(ChannelAutoencoder {
            channels,
            ratio,
            output,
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

    /// Receiver side: [B, C / ratio, H, W] -> [B, C, H, W] (any sign, or
    /// non-negative for [`DecoderOutput::Relu`] files).
    pub fn decode(&self, z: &Tensor, train: bool) -> Result<Tensor> {
        let relu = self.output == DecoderOutput::Relu;
        self.dec.forward_act(&self.expand.forward_t(z, train)?, train, relu)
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
            let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
            let ae = ChannelAutoencoder::new(32, ratio, DecoderOutput::Relu, vb).unwrap();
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
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let err = ChannelAutoencoder::new(32, 3, DecoderOutput::Linear, vb).unwrap_err();
        assert!(err.to_string().contains("ratio 3"), "{err}");
    }

    #[test]
    fn the_linear_decoder_reconstructs_negative_values_the_relu_one_cannot() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let linear = ChannelAutoencoder::new(8, 2, DecoderOutput::Linear, vb.clone()).unwrap();
        // The same parameters (same names) with the old final ReLU.
        let relu = ChannelAutoencoder::new(8, 2, DecoderOutput::Relu, vb).unwrap();
        crate::init::seeded_init(&vars, 3).unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, 8, 6, 6), &dev).unwrap();
        let z = linear.encode(&x, false).unwrap();
        let (yl, yr) = (linear.decode(&z, false).unwrap(), relu.decode(&z, false).unwrap());
        let min = |t: &Tensor| t.min_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(min(&yl) < 0.0, "the linear decoder outputs negative values");
        assert_eq!(min(&yr), 0.0);
        // Where the linear output is positive the two agree (the ReLU is the only difference).
        let (a, b): (Vec<f32>, Vec<f32>) = (
            yl.flatten_all().unwrap().to_vec1().unwrap(),
            yr.flatten_all().unwrap().to_vec1().unwrap(),
        );
        for (l, r) in a.iter().zip(&b) {
            assert!((l.max(0.0) - r).abs() < 1e-5, "{l} {r}");
        }
        // Training mode (batch statistics) has the same property.
        let t = linear.decode(&linear.encode(&x, true).unwrap(), true).unwrap();
        assert!(min(&t) < 0.0);
        assert_eq!(DecoderOutput::parse("linear"), Some(DecoderOutput::Linear));
        assert_eq!(
            DecoderOutput::parse(DecoderOutput::Relu.name()),
            Some(DecoderOutput::Relu)
        );
    }
}
