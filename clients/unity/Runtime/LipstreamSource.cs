// Hosts a LipstreamClient in a scene: subscribes to a room (or publishes, with
// LipstreamMicrophonePublisher), and raises MouthChanged on the main thread when each
// mouth state is due on its audio clock. NOT compiled in this repository's CI (it needs
// UnityEngine); the core it drives is (tests/clients/test_unity.py).
using System;
using Lipstream;
using UnityEngine;

namespace Lipstream.Unity
{
    [AddComponentMenu("Lipstream/Lipstream Source")]
    public sealed class LipstreamSource : MonoBehaviour
    {
        public enum Mode { Subscribe, Publish }

        [Tooltip("Service URL, ws://host:port")]
        public string url = "ws://127.0.0.1:8765";
        [Tooltip("Room to subscribe to, or to publish into (optional when publishing)")]
        public string room = "stage-1";
        [Tooltip("Auth token, if the service has auth on")]
        public string token = "";
        public Mode mode = Mode.Subscribe;
        [Tooltip("Publishers: frames per second asked of the server")]
        public int fps = 24;
        [Tooltip("Publishers: engine settings sent as start.tuning (PROTOCOL.md §Tuning). Only the "
                 + "overridden ones are sent; with none, the engine defaults and no tuning field. "
                 + "Fixed for the session: changes apply from the next StartPublishing.")]
        public TuningSettings tuning = new TuningSettings();
        [Tooltip("Publishers: ask for one 'mouths' message per audio message instead of one 'mouth' "
                 + "per frame (PROTOCOL.md §Mouths): fewer messages, the same frames. Servers from "
                 + "before it refuse it.")]
        public bool mouths = false;
        [Tooltip("Extra delay (s) before a frame is shown, to line up with audio played back later")]
        public float delaySeconds = 0f;

        /// <summary>Raised on the main thread when a mouth state becomes current.</summary>
        public event Action<Mouth> MouthChanged;
        /// <summary>Raised on the main thread for started/ended/dropped/error/subscribed.</summary>
        public event Action<ServerMessage> ControlMessage;

        public LipstreamClient Client { get; private set; }
        public Mouth Current { get; private set; }

        string anchorSession;
        double anchorWall, anchorAudio;

        void OnEnable()
        {
            if (mode == Mode.Subscribe) StartClient(null);
        }

        /// <summary>Publish audio at <paramref name="sampleRate"/> Hz (called by LipstreamMicrophonePublisher),
        /// with <see cref="fps"/> and the overridden <see cref="tuning"/> settings.</summary>
        public LipstreamClient StartPublishing(int sampleRate)
        {
            mode = Mode.Publish;
            StartClient(new StartMessage
            {
                SampleRate = sampleRate,
                Fps = fps,
                Tuning = tuning == null ? null : tuning.ToDictionary(),
                Mouths = mouths,
            });
            return Client;
        }

        void StartClient(StartMessage start)
        {
            StopClient();
            Client = new LipstreamClient(new LipstreamClientOptions
            {
                Url = url,
                Room = string.IsNullOrEmpty(room) ? null : room,
                Token = string.IsNullOrEmpty(token) ? null : token,
                Start = start,
            });
            Client.Start();
        }

        void StopClient()
        {
            if (Client != null) { Client.Dispose(); Client = null; }
            anchorSession = null;
        }

        void OnDisable() { StopClient(); }

        void Update()
        {
            if (Client == null) return;
            ServerMessage e;
            while (Client.Events.TryDequeue(out e))
            {
                var err = e as ErrorMessage;
                if (err != null) Debug.LogWarning("lipstream: " + err.Code + ": " + err.Message);
                if (ControlMessage != null) ControlMessage(e);
            }
            // Audio clock: the first frame of a session anchors it to the wall clock on
            // arrival; later frames are shown at anchor + (time - first time) + delay.
            double now = Time.unscaledTimeAsDouble;
            Mouth head = Client.Mouths.Peek();
            if (head != null && head.Session != anchorSession)
            {
                anchorSession = head.Session;
                anchorWall = now;
                anchorAudio = head.Time;
            }
            Mouth due = Client.Mouths.TakeDue(anchorAudio + (now - anchorWall) - delaySeconds);
            if (due == null) return;
            if (due.Session != anchorSession)
            {
                anchorSession = due.Session;
                anchorWall = now;
                anchorAudio = due.Time;
            }
            Current = due;
            if (MouthChanged != null) MouthChanged(due);
        }
    }
}
