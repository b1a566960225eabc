// The lipstream client on System.Net.WebSockets.ClientWebSocket: publish audio or
// subscribe to a room, with reconnect and a thread-safe queue of mouth states.
// No UnityEngine dependency: Unity components (../LipstreamSource.cs etc.) poll the
// queues from the main thread; plain .NET programs can use the events.
//
// Theory of operation
// -------------------
// Start() runs one background task. Each pass of its loop is one WebSocket connection:
//
//   Connecting ──► Open ──► (publisher) End() ──► ended ──► Ended (stops)
//       │           │
//       │           └─ closed / non-fatal error / shutdown ─┐
//       └─ connect failed ──────────────────────────────────┴─► Reconnecting ──(backoff)──► Connecting
//   fatal error message (bad_settings, unauthorized, ...) ──► Failed (stops)
//   Stop() / Dispose() ──► Stopped (from anywhere)
//
// A publisher sends `start` first, then queued audio in order, then `end` once End() is
// called. A publisher that reconnects starts a new server session (frames count from 0
// again); audio offered while disconnected is refused (TrySendAudio returns false).
// Backoff doubles from BackoffInitialSeconds to BackoffMaxSeconds and resets once a
// connection is open. Every queue is bounded: mouth states drop the oldest when full.
using System;
using System.Collections.Concurrent;
using System.Collections.Generic;
using System.IO;
using System.Net.WebSockets;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Lipstream
{
    public enum ClientState { Idle, Connecting, Open, Reconnecting, Ended, Failed, Stopped }

    public sealed class LipstreamClientOptions
    {
        /// <summary>Service URL, ws://host:port (the endpoint path is added) or a full endpoint URL.</summary>
        public string Url = "ws://127.0.0.1:8765";
        /// <summary>Room to subscribe to (required) or to publish into (optional).</summary>
        public string Room;
        /// <summary>Auth token (sent as ?token=), if the service has auth on.</summary>
        public string Token;
        /// <summary>Settings of a publisher; null makes this client a subscriber.</summary>
        public StartMessage Start;
        public bool Reconnect = true;
        public double BackoffInitialSeconds = 0.5;
        public double BackoffMaxSeconds = 10.0;
        public double ConnectTimeoutSeconds = 10.0;
        /// <summary>Mouth states kept for the consumer; the oldest are dropped beyond this.</summary>
        public int MouthQueueCapacity = 256;
        /// <summary>Audio messages waiting to be sent; TrySendAudio refuses beyond this.</summary>
        public int SendQueueCapacity = 64;
        /// <summary>Largest server message accepted.</summary>
        public int MaxMessageBytes = 1 << 20;
    }

    /// <summary>Capped exponential backoff: Initial, 2·Initial, ... up to Max; Reset() after a success.</summary>
    public sealed class Backoff
    {
        readonly double initial, max;
        double next;

        public Backoff(double initialSeconds, double maxSeconds)
        {
            if (!(initialSeconds > 0) || !(maxSeconds >= initialSeconds))
                throw new ArgumentException("backoff needs 0 < initial <= max, got " + initialSeconds + ", " + maxSeconds);
            initial = initialSeconds;
            max = maxSeconds;
            next = initial;
        }

        public double Next()
        {
            double d = next;
            next = Math.Min(max, next * 2);
            return d;
        }

        public void Reset() { next = initial; }
    }

    /// <summary>Bounded, thread-safe FIFO of mouth states; the oldest go first when full.</summary>
    public sealed class MouthQueue
    {
        readonly object gate = new object();
        readonly Queue<Mouth> q = new Queue<Mouth>();
        public readonly int Capacity;
        long dropped;

        public MouthQueue(int capacity)
        {
            if (capacity < 1) throw new ArgumentException("capacity=" + capacity + " must be >= 1");
            Capacity = capacity;
        }

        /// <summary>Mouth states dropped because the consumer fell behind.</summary>
        public long Dropped { get { lock (gate) return dropped; } }
        public int Count { get { lock (gate) return q.Count; } }

        public void Enqueue(Mouth m)
        {
            lock (gate)
            {
                if (q.Count >= Capacity) { q.Dequeue(); dropped++; }
                q.Enqueue(m);
            }
        }

        public bool TryDequeue(out Mouth m)
        {
            lock (gate)
            {
                if (q.Count == 0) { m = null; return false; }
                m = q.Dequeue();
                return true;
            }
        }

        /// <summary>
        /// The newest mouth state whose audio time is at or before <paramref name="audioTime"/>
        /// (seconds), discarding older ones; null if none is due yet. States of a different
        /// session than the head are treated as due, so a new stream starts at once.
        /// </summary>
        public Mouth TakeDue(double audioTime)
        {
            lock (gate)
            {
                Mouth latest = null;
                while (q.Count > 0)
                {
                    Mouth head = q.Peek();
                    bool newSession = latest != null && head.Session != latest.Session;
                    if (head.Time > audioTime && !newSession) break;
                    latest = q.Dequeue();
                }
                return latest;
            }
        }

        /// <summary>The oldest queued state without removing it; null if empty.</summary>
        public Mouth Peek() { lock (gate) return q.Count > 0 ? q.Peek() : null; }

        public void Clear() { lock (gate) q.Clear(); }
    }

    public sealed class LipstreamClient : IDisposable
    {
        public readonly LipstreamClientOptions Options;
        /// <summary>Mouth states in arrival order, for a consumer on another thread.</summary>
        public readonly MouthQueue Mouths;
        /// <summary>Control messages (started, ended, dropped, error, subscribed), bounded to 64.</summary>
        public readonly ConcurrentQueue<ServerMessage> Events = new ConcurrentQueue<ServerMessage>();

        /// <summary>Every server message, raised on the network thread.</summary>
        public event Action<ServerMessage> MessageReceived;
        /// <summary>State changes, raised on the network thread.</summary>
        public event Action<ClientState> StateChanged;

        readonly CancellationTokenSource cts = new CancellationTokenSource();
        readonly ConcurrentQueue<byte[]> sendQueue = new ConcurrentQueue<byte[]>();
        readonly SemaphoreSlim sendItems = new SemaphoreSlim(0);
        readonly SemaphoreSlim sendSpace;
        readonly Backoff backoff;
        static readonly byte[] EndMarker = new byte[0];
        volatile ClientState state = ClientState.Idle;
        volatile bool endRequested;
        volatile Started started;
        volatile ErrorMessage lastError;
        Task run;
        int connections;

        public LipstreamClient(LipstreamClientOptions options)
        {
            if (options == null) throw new ArgumentNullException("options");
            if (options.Start == null && string.IsNullOrEmpty(options.Room))
                throw new ArgumentException("a subscriber needs Options.Room");
            if (options.Start != null && options.Start.Format != "json")
                throw new ArgumentException("Start.Format=" + options.Start.Format + ": this client parses only \"json\"");
            Options = options;
            Mouths = new MouthQueue(options.MouthQueueCapacity);
            sendSpace = new SemaphoreSlim(options.SendQueueCapacity, options.SendQueueCapacity);
            backoff = new Backoff(options.BackoffInitialSeconds, options.BackoffMaxSeconds);
        }

        public static LipstreamClient Subscriber(string url, string room, string token = null)
        {
            return new LipstreamClient(new LipstreamClientOptions { Url = url, Room = room, Token = token });
        }

        public static LipstreamClient Publisher(string url, StartMessage start, string room = null, string token = null)
        {
            return new LipstreamClient(new LipstreamClientOptions { Url = url, Start = start, Room = room, Token = token });
        }

        public ClientState State { get { return state; } }
        public bool IsPublisher { get { return Options.Start != null; } }
        /// <summary>The publisher session's <c>started</c> (latency, session id), or the last one a subscriber saw.</summary>
        public Started LastStarted { get { return started; } }
        public ErrorMessage LastError { get { return lastError; } }
        /// <summary>Completes when the client stops for good (Ended, Failed or Stopped).</summary>
        public Task Completion { get { return run ?? Task.FromResult(0); } }

        public void Start()
        {
            if (run != null) throw new InvalidOperationException("Start() was already called");
            run = Task.Run(() => RunAsync());
        }

        /// <summary>The endpoint URL of this client (path, room, format, token).</summary>
        public string EndpointUrl()
        {
            var u = new Uri(Options.Url);
            string path = (u.AbsolutePath == "" || u.AbsolutePath == "/")
                ? (IsPublisher ? "/v1/publish" : "/v1/subscribe")
                : u.AbsolutePath;
            var q = new List<string>();
            if (Options.Room != null) q.Add("room=" + Uri.EscapeDataString(Options.Room));
            if (!IsPublisher) q.Add("format=json");
            if (Options.Token != null) q.Add("token=" + Uri.EscapeDataString(Options.Token));
            string query = q.Count > 0 ? "?" + string.Join("&", q.ToArray()) : "";
            return u.Scheme + "://" + u.Authority + path + query;
        }

        // ----------------------------------------------------------------- audio (publishers)

        /// <summary>Queue one audio message (raw PCM in the session's encoding) without waiting.
        /// False if not connected, after End(), or if the send queue is full (live audio: drop it).</summary>
        public bool TrySendAudio(byte[] pcm)
        {
            if (!IsPublisher || endRequested || state != ClientState.Open) return false;
            if (!sendSpace.Wait(0)) return false;
            Push(pcm);
            return true;
        }

        /// <summary>Queue one audio message, waiting for queue space (for files: nothing is dropped).
        /// False if the client stops, or End() was called, before it could be queued.</summary>
        public async Task<bool> SendAudioAsync(byte[] pcm, CancellationToken token = default(CancellationToken))
        {
            if (!IsPublisher) throw new InvalidOperationException("a subscriber cannot send audio");
            if (endRequested) return false;
            using (var linked = CancellationTokenSource.CreateLinkedTokenSource(token, cts.Token))
            {
                try { await sendSpace.WaitAsync(linked.Token).ConfigureAwait(false); }
                catch (OperationCanceledException) { return false; }
            }
            Push(pcm);
            return true;
        }

        public bool TrySendAudio(float[] samples, int offset, int count)
        {
            return TrySendAudio(Encode(samples, offset, count));
        }

        byte[] Encode(float[] samples, int offset, int count)
        {
            if (Options.Start.Encoding == "s16le") return Pcm.ToS16le(samples, offset, count);
            var b = new byte[count * 4];
            Buffer.BlockCopy(samples, offset * 4, b, 0, count * 4);
            if (!BitConverter.IsLittleEndian) throw new PlatformNotSupportedException("big-endian f32le");
            return b;
        }

        void Push(byte[] item)
        {
            sendQueue.Enqueue(item);
            sendItems.Release();
        }

        /// <summary>No more audio: the server flushes, sends the last frames and <c>ended</c>; the client then stops.</summary>
        public void End()
        {
            if (!IsPublisher || endRequested) return;
            endRequested = true;
            Push(EndMarker);
        }

        public void Stop()
        {
            if (state != ClientState.Ended && state != ClientState.Failed) SetState(ClientState.Stopped);
            cts.Cancel();
        }

        public void Dispose()
        {
            Stop();
            try { if (run != null) run.Wait(TimeSpan.FromSeconds(2)); } catch (AggregateException) { }
        }

        // ----------------------------------------------------------------- the connection loop

        void SetState(ClientState s)
        {
            if (state == s) return;
            if (state == ClientState.Stopped || state == ClientState.Ended || state == ClientState.Failed) return;
            state = s;
            var h = StateChanged;
            if (h != null) h(s);
        }

        async Task RunAsync()
        {
            CancellationToken ct = cts.Token;
            while (!ct.IsCancellationRequested)
            {
                bool again;
                try { again = await ConnectionAsync(ct).ConfigureAwait(false); }
                catch (OperationCanceledException) { break; }
                catch (Exception) { again = true; }  // network failure: retry below
                if (!again || !Options.Reconnect || ct.IsCancellationRequested || endRequested && IsPublisher) break;
                SetState(ClientState.Reconnecting);
                try { await Task.Delay(TimeSpan.FromSeconds(backoff.Next()), ct).ConfigureAwait(false); }
                catch (OperationCanceledException) { break; }
            }
            if (ct.IsCancellationRequested) SetState(ClientState.Stopped);
            else if (state != ClientState.Ended && state != ClientState.Failed) SetState(ClientState.Stopped);
        }

        /// <summary>One WebSocket connection; true if the loop should reconnect.</summary>
        async Task<bool> ConnectionAsync(CancellationToken ct)
        {
            SetState(ClientState.Connecting);
            using (var ws = new ClientWebSocket())
            using (var connectTimeout = CancellationTokenSource.CreateLinkedTokenSource(ct))
            {
                connectTimeout.CancelAfter(TimeSpan.FromSeconds(Options.ConnectTimeoutSeconds));
                try { await ws.ConnectAsync(new Uri(EndpointUrl()), connectTimeout.Token).ConfigureAwait(false); }
                catch (Exception)
                {
                    ct.ThrowIfCancellationRequested();
                    return true;
                }
                using (var conn = CancellationTokenSource.CreateLinkedTokenSource(ct))
                {
                    Task sender = null;
                    if (IsPublisher)
                    {
                        // Audio queued for an earlier connection belonged to its session.
                        if (++connections > 1) DrainSendQueue();
                        await SendText(ws, Options.Start.ToJson(), ct).ConfigureAwait(false);
                        sender = SendLoop(ws, conn.Token);
                    }
                    try { return await ReceiveLoop(ws, ct).ConfigureAwait(false); }
                    finally
                    {
                        conn.Cancel();
                        if (sender != null) { try { await sender.ConfigureAwait(false); } catch (Exception) { } }
                        if (ws.State == WebSocketState.Open || ws.State == WebSocketState.CloseReceived)
                        {
                            try
                            {
                                using (var t = new CancellationTokenSource(TimeSpan.FromSeconds(2)))
                                    await ws.CloseOutputAsync(WebSocketCloseStatus.NormalClosure, "", t.Token).ConfigureAwait(false);
                            }
                            catch (Exception) { }
                        }
                    }
                }
            }
        }

        void DrainSendQueue()
        {
            byte[] item;
            while (sendItems.Wait(0) && sendQueue.TryDequeue(out item))
            {
                if (item == EndMarker) { Push(EndMarker); return; }  // keep a pending end
                sendSpace.Release();
            }
        }

        static Task SendText(ClientWebSocket ws, string text, CancellationToken ct)
        {
            byte[] b = Encoding.UTF8.GetBytes(text);
            return ws.SendAsync(new ArraySegment<byte>(b), WebSocketMessageType.Text, true, ct);
        }

        async Task SendLoop(ClientWebSocket ws, CancellationToken ct)
        {
            while (!ct.IsCancellationRequested)
            {
                await sendItems.WaitAsync(ct).ConfigureAwait(false);
                byte[] item;
                if (!sendQueue.TryDequeue(out item)) continue;
                if (item == EndMarker)
                {
                    await SendText(ws, EndMessage.ToJson(), ct).ConfigureAwait(false);
                    return;
                }
                sendSpace.Release();
                if (item.Length > 0)
                    await ws.SendAsync(new ArraySegment<byte>(item), WebSocketMessageType.Binary, true, ct).ConfigureAwait(false);
            }
        }

        async Task<bool> ReceiveLoop(ClientWebSocket ws, CancellationToken ct)
        {
            var buf = new byte[16384];
            var msg = new MemoryStream();
            while (true)
            {
                WebSocketReceiveResult r;
                try { r = await ws.ReceiveAsync(new ArraySegment<byte>(buf), ct).ConfigureAwait(false); }
                catch (WebSocketException) { return true; }  // connection lost: retry
                if (r.MessageType == WebSocketMessageType.Close) return ClosedWithoutEnd();
                msg.Write(buf, 0, r.Count);
                if (msg.Length > Options.MaxMessageBytes) return Fail("server message over " + Options.MaxMessageBytes + " bytes");
                if (!r.EndOfMessage) continue;
                if (r.MessageType == WebSocketMessageType.Binary)
                    return Fail("server sent a binary (msgpack) message; this client asks for format=json");
                string text = Encoding.UTF8.GetString(msg.GetBuffer(), 0, (int)msg.Length);
                msg.SetLength(0);
                ServerMessage m;
                try { m = ServerMessage.Parse(text); }
                catch (ProtocolException e) { return Fail("server sent an invalid message: " + e.Message); }
                bool? verdict = Dispatch(m);
                if (verdict.HasValue) return verdict.Value;
            }
        }

        bool ClosedWithoutEnd()
        {
            // A publisher's `ended` returns before the close; any other close is a reason to retry.
            return true;
        }

        bool Fail(string why)
        {
            lastError = new ErrorMessage { Code = "client", Message = why };
            SetState(ClientState.Failed);
            return false;
        }

        /// <summary>Handle one message; a value ends the connection (true = reconnect).</summary>
        bool? Dispatch(ServerMessage m)
        {
            var mouth = m as Mouth;
            var batch = m as MouthsMessage;
            if (mouth != null) Mouths.Enqueue(mouth);
            else if (batch != null)
            {
                foreach (var f in batch.Frames) Mouths.Enqueue(f);
            }
            else
            {
                Events.Enqueue(m);
                ServerMessage old;
                while (Events.Count > 64 && Events.TryDequeue(out old)) { }
            }
            var st = m as Started;
            if (st != null) started = st;
            if (m is Started && IsPublisher || m is Subscribed)
            {
                backoff.Reset();
                SetState(ClientState.Open);
            }
            var h = MessageReceived;
            if (h != null) h(m);
            var ended = m as Ended;
            if (ended != null && IsPublisher)
            {
                if (endRequested && ended.Reason == "end")
                {
                    SetState(ClientState.Ended);
                    return false;
                }
                return true;  // shutdown: reconnect into a new session
            }
            var err = m as ErrorMessage;
            if (err != null)
            {
                lastError = err;
                if (err.IsFatal)
                {
                    SetState(ClientState.Failed);
                    return false;
                }
                return true;
            }
            return null;
        }
    }
}
