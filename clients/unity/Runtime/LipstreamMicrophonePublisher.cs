// Publishes a microphone to lipstream through a LipstreamSource (which then shows the
// returned mouth states). Reads Microphone clip samples each frame, resamples when the
// device rate is not one the service takes, and sends s16le. NOT compiled in this
// repository's CI (needs UnityEngine); Pcm/Resampler/LipstreamClient are.
using Lipstream;
using UnityEngine;

namespace Lipstream.Unity
{
    [AddComponentMenu("Lipstream/Lipstream Microphone Publisher")]
    [RequireComponent(typeof(LipstreamSource))]
    public sealed class LipstreamMicrophonePublisher : MonoBehaviour
    {
        [Tooltip("Microphone device name; empty = default")]
        public string device = "";
        [Tooltip("Rate asked of the microphone")]
        public int microphoneRate = 48000;
        [Tooltip("Rate sent to the service (one it takes; 16000 saves bandwidth)")]
        public int publishRate = 16000;

        AudioClip clip;
        int readPos;
        Resampler resampler;
        LipstreamClient client;

        void Start()
        {
            string dev = string.IsNullOrEmpty(device) ? null : device;
            clip = Microphone.Start(dev, true, 1, microphoneRate);
            int rate = clip.frequency;
            int outRate = Pcm.PublishRate(publishRate);
            resampler = rate == outRate ? null : new Resampler(rate, outRate);
            client = GetComponent<LipstreamSource>().StartPublishing(outRate);
        }

        void Update()
        {
            if (clip == null || client == null) return;
            string dev = string.IsNullOrEmpty(device) ? null : device;
            int pos = Microphone.GetPosition(dev);
            int n = (pos - readPos + clip.samples) % clip.samples;
            if (n == 0) return;
            // GetData wraps around the looping clip by itself.
            var chunk = new float[n];
            clip.GetData(chunk, readPos);
            readPos = pos;
            float[] outp = resampler == null ? chunk : resampler.Process(chunk, 0, n);
            if (outp.Length > 0) client.TrySendAudio(outp, 0, outp.Length);  // false while reconnecting: dropped
        }

        void OnDisable()
        {
            string dev = string.IsNullOrEmpty(device) ? null : device;
            if (Microphone.IsRecording(dev)) Microphone.End(dev);
            if (client != null) client.End();
        }
    }
}
