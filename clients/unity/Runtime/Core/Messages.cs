// lipstream wire protocol v1 messages (PROTOCOL.md at the repository root).
// Client → server: StartMessage, EndMessage (JSON text) and raw PCM (binary).
// Server → client: Started, Mouth, Dropped, Ended, ErrorMessage, Subscribed (JSON text;
// this client always asks for "format":"json", so mouth messages are JSON text too).
// Parsing ignores fields it does not know (servers may add fields within a version)
// and throws ProtocolException naming any required field that is missing or mistyped.
using System;
using System.Collections.Generic;
using System.Globalization;

namespace Lipstream
{
    /// <summary>A server message broke the protocol; Message names the bad field or value.</summary>
    public sealed class ProtocolException : Exception
    {
        public ProtocolException(string message) : base(message) { }
    }

    public static class Protocol
    {
        public const int Version = 1;
        public static readonly int[] SampleRates = { 8000, 16000, 22050, 24000, 32000, 44100, 48000 };
        public static readonly int[] FrameRates = { 12, 15, 24, 25, 30, 48, 50, 60 };
    }

    /// <summary>Client → server <c>start</c> (§Start). Null optional fields are left to the server.</summary>
    public sealed class StartMessage
    {
        public int SampleRate = 16000;
        /// <summary>"s16le" or "f32le".</summary>
        public string Encoding = "s16le";
        public int Fps = 24;
        /// <summary>Streaming look-ahead in ms; null = the engine default.</summary>
        public double? LookaheadMs;
        /// <summary>"auto", "male", "female"; null = server default ("auto").</summary>
        public string Gender;
        /// <summary>"streaming", "offline", "reference"; null = server default ("streaming").</summary>
        public string Filter;
        /// <summary>Per-frame outputs; null = all the server has.</summary>
        public string[] Outputs;
        /// <summary>Mouth message format. This client parses only "json".</summary>
        public string Format = "json";
        /// <summary>Engine settings by name (tau1, smoothing, ...; PROTOCOL.md §Tuning):
        /// numbers, bools or strings. Null or empty = the defaults (and no "tuning" field).</summary>
        public Dictionary<string, object> Tuning;
        /// <summary>True: one <c>mouths</c> message per audio message instead of one
        /// <c>mouth</c> per frame (§Mouths). Sent only when true (older servers refuse it).</summary>
        public bool Mouths;

        public Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "start";
            d["v"] = Protocol.Version;
            d["sample_rate"] = SampleRate;
            d["encoding"] = Encoding;
            d["fps"] = Fps;
            d["lookahead_ms"] = LookaheadMs.HasValue ? (object)LookaheadMs.Value : null;
            if (Gender != null) d["gender"] = Gender;
            if (Filter != null) d["filter"] = Filter;
            if (Outputs != null) d["outputs"] = new List<string>(Outputs);
            d["format"] = Format;
            // Only when set: servers from before start.tuning refuse unknown fields.
            if (Tuning != null && Tuning.Count > 0) d["tuning"] = new Dictionary<string, object>(Tuning);
            if (Mouths) d["mouths"] = true;
            return d;
        }

        public string ToJson() { return Json.Serialize(ToDictionary()); }
    }

    /// <summary>Client → server <c>end</c>: no more audio (§End).</summary>
    public static class EndMessage
    {
        public static string ToJson() { return "{\"type\":\"end\"}"; }
    }

    /// <summary>Any server → client message; <see cref="Parse"/> returns the typed subclass.</summary>
    public abstract class ServerMessage
    {
        /// <summary>The decoded JSON object, with any fields this client does not know.</summary>
        public Dictionary<string, object> Raw;

        public abstract string Type { get; }

        /// <summary>The message's fields as this client understood them (for logs and tests).</summary>
        public abstract Dictionary<string, object> ToDictionary();

        public string ToJson() { return Json.Serialize(ToDictionary()); }

        public static ServerMessage Parse(string text)
        {
            object o;
            try { o = Json.Parse(text); }
            catch (JsonException e) { throw new ProtocolException(e.Message); }
            var d = o as Dictionary<string, object>;
            if (d == null) throw new ProtocolException("server message must be a JSON object");
            return FromDictionary(d);
        }

        public static ServerMessage FromDictionary(Dictionary<string, object> d)
        {
            string t = F.Str(d, "type");
            ServerMessage m;
            switch (t)
            {
                case "mouth": m = Mouth.From(d); break;
                case "mouths": m = MouthsMessage.From(d); break;
                case "started": m = Started.From(d); break;
                case "dropped": m = new Dropped { Count = F.Int(d, "count"), Total = F.Int(d, "total") }; break;
                case "ended":
                    m = new Ended
                    {
                        Session = F.Str(d, "session"),
                        Frames = F.Int(d, "frames"),
                        Samples = F.Long(d, "samples"),
                        Reason = d.ContainsKey("reason") ? F.Str(d, "reason") : "end",
                    };
                    break;
                case "error": m = new ErrorMessage { Code = F.Str(d, "code"), Message = F.Str(d, "message") }; break;
                case "subscribed":
                    m = new Subscribed
                    {
                        V = F.Int(d, "v"), Room = F.Str(d, "room"), Format = F.Str(d, "format"),
                        Worker = d.ContainsKey("worker") ? F.OptInt(d, "worker") : null,
                    };
                    break;
                default: throw new ProtocolException("unknown message type '" + t + "'");
            }
            m.Raw = d;
            return m;
        }
    }

    /// <summary>One frame of mouth state (§Mouth), stamped with the audio position it describes.</summary>
    public sealed class Mouth : ServerMessage
    {
        public string Session;
        /// <summary>Frame number from the start of the stream at the session's fps.</summary>
        public int FrameIndex;
        /// <summary>Audio sample position (at the publisher's sample rate) this frame describes.</summary>
        public long Sample;
        /// <summary>Audio time in seconds: frame / fps.</summary>
        public double Time;
        /// <summary>Key image: 0 closed, 1 partly open, 2 open (null if not requested).</summary>
        public int? Key;
        /// <summary>Lip height 0 (closed) .. 1 (widest) (null if not requested).</summary>
        public double? LipHeight;
        /// <summary>Viseme class name, once the engine sends it; else null.</summary>
        public string Viseme;
        /// <summary>Oculus/OpenXR 15 viseme weights (sil, PP, ..., ou), once the engine sends them.</summary>
        public Dictionary<string, double> Oculus;
        /// <summary>ARKit mouth blendshape weights (jawOpen, ...), once the engine sends them.</summary>
        public Dictionary<string, double> Arkit;

        public override string Type { get { return "mouth"; } }

        internal static Mouth From(Dictionary<string, object> d)
        {
            var m = new Mouth
            {
                Session = F.Str(d, "session"),
                FrameIndex = F.Int(d, "frame"),
                Sample = F.Long(d, "sample"),
                Time = F.Num(d, "time"),
            };
            if (d.ContainsKey("key")) m.Key = F.Int(d, "key");
            if (d.ContainsKey("lip_height")) m.LipHeight = F.Num(d, "lip_height");
            if (d.ContainsKey("viseme") && d["viseme"] is string) m.Viseme = (string)d["viseme"];
            m.Oculus = F.Weights(d, "oculus");
            m.Arkit = F.Weights(d, "arkit");
            return m;
        }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "mouth";
            d["session"] = Session;
            foreach (var e in FrameDictionary()) d[e.Key] = e.Value;
            return d;
        }

        /// <summary>The frame object: this message without type and session (an element of
        /// <c>mouths.frames</c>, and of <c>lipstream analyze</c>'s frames).</summary>
        public Dictionary<string, object> FrameDictionary()
        {
            var d = new Dictionary<string, object>();
            d["frame"] = FrameIndex;
            d["time"] = Time;
            d["sample"] = Sample;
            if (Key.HasValue) d["key"] = Key.Value;
            if (LipHeight.HasValue) d["lip_height"] = LipHeight.Value;
            if (Viseme != null) d["viseme"] = Viseme;
            if (Oculus != null) d["oculus"] = Oculus;
            if (Arkit != null) d["arkit"] = Arkit;
            return d;
        }
    }

    /// <summary>Every frame one audio message decided (§Mouths), for a publisher that asked for them.
    /// The client queues each frame as the <see cref="Mouth"/> it stands for.</summary>
    public sealed class MouthsMessage : ServerMessage
    {
        public string Session;
        public List<Mouth> Frames;

        public override string Type { get { return "mouths"; } }

        internal static MouthsMessage From(Dictionary<string, object> d)
        {
            var m = new MouthsMessage { Session = F.Str(d, "session"), Frames = new List<Mouth>() };
            var frames = d.ContainsKey("frames") ? d["frames"] as List<object> : null;
            if (frames == null || frames.Count == 0)
                throw new ProtocolException("mouths message needs a non-empty list 'frames'");
            foreach (object o in frames)
            {
                var f = o as Dictionary<string, object>;
                if (f == null) throw new ProtocolException("mouths frames must be objects");
                var one = new Dictionary<string, object>(f);
                one["session"] = m.Session;
                m.Frames.Add(Mouth.From(one));
            }
            return m;
        }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "mouths";
            d["session"] = Session;
            var frames = new List<object>();
            foreach (var f in Frames) frames.Add(f.FrameDictionary());
            d["frames"] = frames;
            return d;
        }
    }

    /// <summary>The session is open (§Started): settings echoed, plus session id, latency, room.</summary>
    public sealed class Started : ServerMessage
    {
        public int V;
        public string Session;
        /// <summary>Algorithmic latency; null for the offline filters.</summary>
        public double? LatencyMs;
        public long? LatencySamples;
        public int SampleRate;
        public string Encoding;
        public int Fps;
        public double? LookaheadMs;
        public string Gender;
        public string Filter;
        public List<string> Outputs;
        public string Format;
        public string Room;
        /// <summary>Every engine setting in effect (names may be new to this client); null if not sent.</summary>
        public Dictionary<string, object> Tuning;
        /// <summary>Index of the server process serving the publisher; null if not sent.</summary>
        public int? Worker;
        /// <summary>True when frames come as <c>mouths</c> messages (§Mouths).</summary>
        public bool Mouths;
        /// <summary>Look-ahead in effect, in output frames; null for the offline filters or if not sent.</summary>
        public int? LookaheadFrames;

        public override string Type { get { return "started"; } }

        internal static Started From(Dictionary<string, object> d)
        {
            var s = new Started
            {
                V = F.Int(d, "v"),
                Session = F.Str(d, "session"),
                LatencyMs = F.OptNum(d, "latency_ms"),
                LatencySamples = F.OptLong(d, "latency_samples"),
                SampleRate = F.Int(d, "sample_rate"),
                Encoding = F.Str(d, "encoding"),
                Fps = F.Int(d, "fps"),
                LookaheadMs = F.OptNum(d, "lookahead_ms"),
                Gender = F.Str(d, "gender"),
                Filter = F.Str(d, "filter"),
                Outputs = F.Strs(d, "outputs"),
                Format = F.Str(d, "format"),
                Room = d.ContainsKey("room") ? F.OptStr(d, "room") : null,
                Tuning = d.ContainsKey("tuning") ? F.Dict(d, "tuning") : null,
                Worker = d.ContainsKey("worker") ? F.OptInt(d, "worker") : null,
                Mouths = d.ContainsKey("mouths") && d["mouths"] is bool && (bool)d["mouths"],
                LookaheadFrames = d.ContainsKey("lookahead_frames") ? F.OptInt(d, "lookahead_frames") : null,
            };
            if (s.V != Protocol.Version)
                throw new ProtocolException("started v=" + s.V + " is not " + Protocol.Version);
            return s;
        }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "started";
            d["v"] = V;
            d["session"] = Session;
            d["latency_ms"] = LatencyMs.HasValue ? (object)LatencyMs.Value : null;
            d["latency_samples"] = LatencySamples.HasValue ? (object)LatencySamples.Value : null;
            d["sample_rate"] = SampleRate;
            d["encoding"] = Encoding;
            d["fps"] = Fps;
            d["lookahead_ms"] = LookaheadMs.HasValue ? (object)LookaheadMs.Value : null;
            d["gender"] = Gender;
            d["filter"] = Filter;
            d["outputs"] = Outputs;
            d["format"] = Format;
            d["room"] = Room;
            if (Tuning != null) d["tuning"] = Tuning;
            if (Worker.HasValue) d["worker"] = Worker.Value;
            if (Mouths) d["mouths"] = true;
            if (LookaheadFrames.HasValue) d["lookahead_frames"] = LookaheadFrames.Value;
            return d;
        }
    }

    /// <summary>A slow subscriber lost Count mouth messages just before the next one (§Subscribe).</summary>
    public sealed class Dropped : ServerMessage
    {
        public int Count;
        public int Total;
        public override string Type { get { return "dropped"; } }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "dropped";
            d["count"] = Count;
            d["total"] = Total;
            return d;
        }
    }

    /// <summary>The session is over (§Ended); Reason is "end", "shutdown" or "disconnect".</summary>
    public sealed class Ended : ServerMessage
    {
        public string Session;
        public int Frames;
        public long Samples;
        public string Reason;
        public override string Type { get { return "ended"; } }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "ended";
            d["session"] = Session;
            d["frames"] = Frames;
            d["samples"] = Samples;
            d["reason"] = Reason;
            return d;
        }
    }

    /// <summary>The last message before the server closes (§Errors). Code is from PROTOCOL.md.</summary>
    public sealed class ErrorMessage : ServerMessage
    {
        public string Code;
        public string Message;
        public override string Type { get { return "error"; } }

        /// <summary>Errors that the same request would get again: do not reconnect.</summary>
        public bool IsFatal
        {
            get
            {
                switch (Code)
                {
                    case "capacity": case "idle_timeout": case "internal": return false;
                    default: return true;
                }
            }
        }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "error";
            d["code"] = Code;
            d["message"] = Message;
            return d;
        }
    }

    /// <summary>The subscription is open (§Subscribe).</summary>
    public sealed class Subscribed : ServerMessage
    {
        public int V;
        public string Room;
        public string Format;
        /// <summary>Index of the server process serving this subscription; null if not sent.</summary>
        public int? Worker;
        public override string Type { get { return "subscribed"; } }

        public override Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            d["type"] = "subscribed";
            d["v"] = V;
            d["room"] = Room;
            d["format"] = Format;
            if (Worker.HasValue) d["worker"] = Worker.Value;
            return d;
        }
    }

    /// <summary>Typed field access with errors that name the field.</summary>
    static class F
    {
        static object Get(Dictionary<string, object> d, string k)
        {
            object v;
            if (!d.TryGetValue(k, out v)) throw new ProtocolException("message needs field '" + k + "'");
            return v;
        }

        static ProtocolException Bad(string k, object v, string want)
        {
            string shown = v == null ? "null" : Json.Serialize(v);
            if (shown.Length > 60) shown = shown.Substring(0, 57) + "...";
            return new ProtocolException(k + "=" + shown + " must be " + want);
        }

        public static string Str(Dictionary<string, object> d, string k)
        {
            var s = Get(d, k) as string;
            if (s == null) throw Bad(k, d[k], "a string");
            return s;
        }

        public static string OptStr(Dictionary<string, object> d, string k)
        {
            object v = Get(d, k);
            if (v == null) return null;
            var s = v as string;
            if (s == null) throw Bad(k, v, "a string or null");
            return s;
        }

        public static long Long(Dictionary<string, object> d, string k)
        {
            object v = Get(d, k);
            if (!(v is long)) throw Bad(k, v, "an integer");
            return (long)v;
        }

        public static int Int(Dictionary<string, object> d, string k)
        {
            long l = Long(d, k);
            if (l < int.MinValue || l > int.MaxValue) throw Bad(k, l, "a 32-bit integer");
            return (int)l;
        }

        public static long? OptLong(Dictionary<string, object> d, string k)
        {
            return Get(d, k) == null ? (long?)null : Long(d, k);
        }

        public static int? OptInt(Dictionary<string, object> d, string k)
        {
            return Get(d, k) == null ? (int?)null : Int(d, k);
        }

        /// <summary>An object of JSON scalars (numbers, bools, strings), as <c>started.tuning</c>.</summary>
        public static Dictionary<string, object> Dict(Dictionary<string, object> d, string k)
        {
            var o = Get(d, k) as Dictionary<string, object>;
            if (o == null) throw Bad(k, d[k], "an object");
            foreach (var e in o)
                if (!(e.Value is long || e.Value is double || e.Value is bool || e.Value is string))
                    throw Bad(k + "." + e.Key, e.Value, "a number, a string or true/false");
            return new Dictionary<string, object>(o);
        }

        public static double Num(Dictionary<string, object> d, string k)
        {
            object v = Get(d, k);
            if (v is long) return (long)v;
            if (v is double) return (double)v;
            throw Bad(k, v, "a number");
        }

        public static double? OptNum(Dictionary<string, object> d, string k)
        {
            return Get(d, k) == null ? (double?)null : Num(d, k);
        }

        public static List<string> Strs(Dictionary<string, object> d, string k)
        {
            var a = Get(d, k) as List<object>;
            if (a == null) throw Bad(k, d[k], "a list of strings");
            var r = new List<string>();
            foreach (object x in a)
            {
                var s = x as string;
                if (s == null) throw Bad(k, d[k], "a list of strings");
                r.Add(s);
            }
            return r;
        }

        /// <summary>An optional {name: weight} object; null when absent or not an object.</summary>
        public static Dictionary<string, double> Weights(Dictionary<string, object> d, string k)
        {
            object v;
            if (!d.TryGetValue(k, out v)) return null;
            var o = v as Dictionary<string, object>;
            if (o == null) return null;
            var r = new Dictionary<string, double>();
            foreach (var e in o)
            {
                if (e.Value is long) r[e.Key] = (long)e.Value;
                else if (e.Value is double) r[e.Key] = (double)e.Value;
            }
            return r;
        }
    }
}
