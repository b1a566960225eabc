// PCM helpers for publishers: float samples → s16le / f32le bytes, and a streaming
// resampler for microphones whose rate the service does not take (PROTOCOL.md §Start).
using System;

namespace Lipstream
{
    public static class Pcm
    {
        /// <summary>Floats in [-1, 1] → int16 little-endian bytes (clipped, rounded).</summary>
        public static byte[] ToS16le(float[] samples, int offset, int count)
        {
            var b = new byte[count * 2];
            for (int i = 0; i < count; i++)
            {
                float x = samples[offset + i];
                if (float.IsNaN(x)) x = 0f;
                int v = (int)Math.Round(x * 32768.0);
                if (v > 32767) v = 32767;
                if (v < -32768) v = -32768;
                b[2 * i] = (byte)(v & 0xff);
                b[2 * i + 1] = (byte)((v >> 8) & 0xff);
            }
            return b;
        }

        /// <summary>int16 samples → little-endian bytes.</summary>
        public static byte[] ToS16le(short[] samples, int offset, int count)
        {
            var b = new byte[count * 2];
            for (int i = 0; i < count; i++)
            {
                short v = samples[offset + i];
                b[2 * i] = (byte)(v & 0xff);
                b[2 * i + 1] = (byte)((v >> 8) & 0xff);
            }
            return b;
        }

        /// <summary>The sample rate to publish a source of <paramref name="rate"/> Hz at:
        /// itself if the service takes it, else 16000.</summary>
        public static int PublishRate(int rate)
        {
            return Array.IndexOf(Protocol.SampleRates, rate) >= 0 ? rate : 16000;
        }
    }

    /// <summary>
    /// Streaming linear-interpolation resampler with a moving-average pre-filter when
    /// downsampling (enough for lip-sync, whose cues are below 4 kHz). Feed any chunk
    /// size; the output does not depend on how the input was split.
    /// </summary>
    public sealed class Resampler
    {
        public readonly int InRate, OutRate;
        readonly double step;       // input samples per output sample
        readonly int taps;          // moving-average length (1 = none)
        readonly float[] ring;
        int ringPos;
        double ringSum;
        double pos;                 // position of the next output, in input samples after `prev`
        float prev;
        bool havePrev;

        public Resampler(int inRate, int outRate)
        {
            if (inRate <= 0 || outRate <= 0) throw new ArgumentException("rates must be > 0");
            InRate = inRate;
            OutRate = outRate;
            step = (double)inRate / outRate;
            taps = Math.Max(1, (int)Math.Floor(step));
            ring = new float[taps];
        }

        public float[] Process(float[] input, int offset, int count)
        {
            var outp = new System.Collections.Generic.List<float>((int)(count / step) + 2);
            for (int i = 0; i < count; i++)
            {
                // Moving average (causal) over `taps` inputs.
                ringSum += input[offset + i] - ring[ringPos];
                ring[ringPos] = input[offset + i];
                ringPos = (ringPos + 1) % taps;
                float cur = (float)(ringSum / taps);
                if (!havePrev) { prev = cur; havePrev = true; outp.Add(cur); pos = step; continue; }
                // Outputs between prev (at 0) and cur (at 1).
                while (pos <= 1.0)
                {
                    outp.Add((float)(prev + (cur - prev) * pos));
                    pos += step;
                }
                pos -= 1.0;
                prev = cur;
            }
            return outp.ToArray();
        }
    }
}
