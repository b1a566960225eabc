// Test driver for the Unity package's pure C# core (clients/unity/Runtime/Core), compiled
// with Mono's mcs and run by tests/clients/test_unity.py. It prints JSON lines that the
// Python test compares with the golden examples and with `lipstream analyze`.
//
//   CoreTest.exe golden DIR            parse every s2c-*.json; print the start/end messages
//   CoreTest.exe stream URL WAV [tuned] publish a 16-bit mono WAV (with Tuned()); print every mouth state
//   CoreTest.exe subscribe URL ROOM    print "subscribed", then the room's mouth states until ended
//   CoreTest.exe units                 Backoff, MouthQueue, Resampler, MouthShapes, bad input
//   CoreTest.exe tuning TEXT...        TuningSettings: the objects it builds; ParseValue of each TEXT
using System;
using System.Collections.Generic;
using System.IO;
using System.Threading;
using System.Threading.Tasks;
using Lipstream;

static class CoreTest
{
    static readonly TimeSpan Wait = TimeSpan.FromSeconds(60);

    static int Main(string[] args)
    {
        Console.Out.NewLine = "\n";
        switch (args[0])
        {
            case "golden": return Golden(args[1]);
            case "stream": return Stream(args[1], args[2], Array.IndexOf(args, "tuned") > 2, Array.IndexOf(args, "mouths") > 2);
            case "tuning": return Tuning(args);
            case "subscribe": return Subscribe(args[1], args[2]);
            case "units": return Units();
        }
        Console.Error.WriteLine("unknown mode " + args[0]);
        return 2;
    }

    static void Line(string kind, string name, object value)
    {
        var d = new Dictionary<string, object>();
        d["kind"] = kind;
        d["name"] = name;
        d["value"] = value;
        Console.WriteLine(Json.Serialize(d));
    }

    static int Golden(string dir)
    {
        var files = Directory.GetFiles(dir, "s2c-*.json");
        Array.Sort(files, StringComparer.Ordinal);
        foreach (string f in files)
        {
            ServerMessage m = ServerMessage.Parse(File.ReadAllText(f));
            Line("parsed", Path.GetFileName(f), m.ToDictionary());
            Line("type", Path.GetFileName(f), m.GetType().Name);
            // The v1 additions, read from the typed properties (not from Raw).
            var typed = new Dictionary<string, object>();
            var st = m as Started;
            if (st != null)
            {
                typed["worker"] = st.Worker.HasValue ? (object)st.Worker.Value : null;
                typed["tuning"] = st.Tuning;
            }
            var sub = m as Subscribed;
            if (sub != null) typed["worker"] = sub.Worker.HasValue ? (object)sub.Worker.Value : null;
            if (typed.Count > 0) Line("typed", Path.GetFileName(f), typed);
        }
        // The start messages of the golden files, built with the C# API.
        var full = new StartMessage
        {
            SampleRate = 16000, Encoding = "s16le", Fps = 24, LookaheadMs = null, Gender = "auto",
            Filter = "streaming", Outputs = new[] { "key", "lip_height" }, Format = "msgpack",
        };
        Line("sent", "c2s-start.json", full.ToDictionary());
        var minimal = new StartMessage { SampleRate = 48000, Encoding = "f32le", Fps = 60, LookaheadMs = 50 };
        Line("sent", "c2s-start-minimal-json.json", minimal.ToDictionary());
        var tuned = new StartMessage
        {
            SampleRate = 16000,
            Tuning = new Dictionary<string, object> { { "tau1", 0.03 }, { "tau2", 0.04 }, { "alpha", 0.4 }, { "smoothing", 9 } },
        };
        Line("sent", "c2s-start-tuning.json", tuned.ToDictionary());
        Line("sent", "c2s-end.json", Json.Parse(EndMessage.ToJson()));
        var batched = new StartMessage { SampleRate = 16000, Outputs = new[] { "key", "lip_height" }, Mouths = true };
        Line("sent", "c2s-start-mouths.json", batched.ToDictionary());
        // The same tuned start from the inspector's fields (LipstreamSource.tuning).
        var fields = new TuningSettings
        {
            overrideTau1 = true, tau1 = 0.03, overrideTau2 = true, tau2 = 0.04,
            overrideAlpha = true, alpha = 0.4, overrideSmoothing = true, smoothing = 9,
        };
        Line("settings", "c2s-start-tuning.json", new StartMessage { SampleRate = 16000, Tuning = fields.ToDictionary() }.ToDictionary());
        return 0;
    }

    /// <summary>The settings of "stream URL WAV tuned": typed fields, an enum and an extra entry.</summary>
    static TuningSettings Tuned()
    {
        var t = new TuningSettings
        {
            overrideSmoothing = true, smoothing = 9, overrideTau1 = true, tau1 = 0.03,
            overrideQuantiser = true, quantiser = Quantiser.Level,
        };
        t.extra.Add(new TuningEntry("horizon", "2"));
        return t;
    }

    static int Tuning(string[] args)
    {
        var none = new TuningSettings();
        Line("none", "tuning", none.ToDictionary());
        Line("none", "start", new StartMessage { SampleRate = 16000, Tuning = none.ToDictionary() }.ToDictionary());
        // Every toggle on: every name, with the default values next to the toggles.
        var all = new TuningSettings
        {
            overrideLpcCutoffHz = true, overrideLpcOrder = true, overridePower = true,
            overridePowerThreshold = true, overrideAlpha = true, overrideDecay = true,
            overrideSmoothing = true, overrideTau1 = true, overrideTau2 = true,
            overrideClosureDetect = true, overrideLabialClosure = true, overrideValleyKeys = true, overrideMinValleyDepth = true,
            overrideValleyCloseBelow = true, overrideCausalEmphasis = true, overrideKeys = true,
            overrideQuantiser = true,
            overridePartLevel = true, overrideOpenLevel = true, overrideCloseValleyDepth = true,
            overrideDisk = true, overrideHorizon = true,
        };
        Line("all", "tuning", all.ToDictionary());
        // Types of the values, as the JSON writer sees them (int stays integral, double gets ".0").
        var types = new Dictionary<string, object>();
        foreach (var e in all.ToDictionary()) types[e.Key] = e.Value.GetType().Name;
        Line("types", "tuning", types);
        all.power = PowerMode.Fixed;
        all.quantiser = Quantiser.Level;
        all.closureDetect = false;
        Line("enums", "tuning", all.ToDictionary());
        // Extra entries: trimmed names, parsed values, empty names skipped, last one wins.
        var extra = new TuningSettings { overrideSmoothing = true, smoothing = 9 };
        extra.extra.Add(new TuningEntry(" smoothing ", "7"));
        extra.extra.Add(new TuningEntry("", "0.5"));
        extra.extra.Add(null);
        extra.extra.Add(new TuningEntry("quantiser", "level"));
        extra.extra.Add(new TuningEntry("future_knob", "true"));
        Line("extra", "tuning", extra.ToDictionary());
        var onlyBlank = new TuningSettings();
        onlyBlank.extra.Add(new TuningEntry("  ", "1"));
        Line("blank", "tuning", onlyBlank.ToDictionary());
        Line("tuned", "tuning", Tuned().ToDictionary());
        for (int i = 1; i < args.Length; i++) Line("parsed", args[i], TuningSettings.ParseValue(args[i]));
        return 0;
    }

    static short[] ReadWav16(string path, out int rate)
    {
        byte[] b = File.ReadAllBytes(path);
        if (b.Length < 12 || BitConverter.ToInt32(b, 0) != 0x46464952) throw new Exception("not RIFF");
        int pos = 12, channels = 0, bits = 0;
        rate = 0;
        while (pos + 8 <= b.Length)
        {
            int id = BitConverter.ToInt32(b, pos), size = BitConverter.ToInt32(b, pos + 4);
            int body = pos + 8;
            if (id == 0x20746d66)  // "fmt "
            {
                channels = BitConverter.ToInt16(b, body + 2);
                rate = BitConverter.ToInt32(b, body + 4);
                bits = BitConverter.ToInt16(b, body + 14);
            }
            else if (id == 0x61746164)  // "data"
            {
                if (channels != 1 || bits != 16) throw new Exception("need 16-bit mono");
                int n = Math.Min(size, b.Length - body) / 2;
                var x = new short[n];
                Buffer.BlockCopy(b, body, x, 0, n * 2);
                return x;
            }
            pos = body + size + (size & 1);
        }
        throw new Exception("no data chunk");
    }

    static void PrintMouth(Mouth m)
    {
        Line("mouth", m.Session, m.ToDictionary());
    }

    static int Stream(string url, string wav, bool tuned, bool mouths)
    {
        int rate;
        short[] x = ReadWav16(wav, out rate);
        var start = new StartMessage { SampleRate = rate, Tuning = tuned ? Tuned().ToDictionary() : null, Mouths = mouths };
        var states = new List<string>();
        using (var c = LipstreamClient.Publisher(url, start))
        {
            c.StateChanged += s => { lock (states) states.Add(s.ToString()); };
            c.Start();
            const int chunk = 1000;
            for (int off = 0; off < x.Length; off += chunk)
            {
                int n = Math.Min(chunk, x.Length - off);
                if (!c.SendAudioAsync(Pcm.ToS16le(x, off, n)).Result) throw new Exception("audio refused");
            }
            c.End();
            if (!c.Completion.Wait(Wait)) throw new Exception("no ended within " + Wait);
            Mouth m;
            while (c.Mouths.TryDequeue(out m)) PrintMouth(m);
            ServerMessage e;
            while (c.Events.TryDequeue(out e)) Line("event", e.Type, e.ToDictionary());
            lock (states) Line("states", c.State.ToString(), states);
            return c.State == ClientState.Ended ? 0 : 1;
        }
    }

    static int Subscribe(string url, string room)
    {
        var done = new ManualResetEventSlim();
        var states = new List<string>();
        using (var c = LipstreamClient.Subscriber(url, room))
        {
            c.StateChanged += s =>
            {
                lock (states) states.Add(s.ToString());
                Console.WriteLine("state " + s);
                Console.Out.Flush();
            };
            c.MessageReceived += msg =>
            {
                if (msg is Subscribed) { Console.WriteLine("subscribed"); Console.Out.Flush(); }
                if (msg is Ended) done.Set();
            };
            c.Start();
            if (!done.Wait(Wait)) throw new Exception("no ended within " + Wait);
            Mouth m;
            while (c.Mouths.TryDequeue(out m)) PrintMouth(m);
            lock (states) Line("states", c.State.ToString(), states);
        }
        return 0;
    }

    static void Check(bool ok, string what)
    {
        if (!ok) throw new Exception("check failed: " + what);
        Line("ok", what, true);
    }

    static int Units()
    {
        var b = new Backoff(0.5, 4);
        Check(b.Next() == 0.5 && b.Next() == 1 && b.Next() == 2 && b.Next() == 4 && b.Next() == 4, "backoff doubles to its cap");
        b.Reset();
        Check(b.Next() == 0.5, "backoff resets");

        var q = new MouthQueue(3);
        for (int i = 0; i < 5; i++) q.Enqueue(new Mouth { Session = "s", FrameIndex = i, Time = i / 24.0 });
        Check(q.Count == 3 && q.Dropped == 2, "queue keeps the newest when full");
        Mouth due = q.TakeDue(3.5 / 24.0);
        Check(due != null && due.FrameIndex == 3 && q.Count == 1, "TakeDue returns the newest due frame");
        Check(q.TakeDue(3.5 / 24.0) == null, "nothing due before its time");
        q.Enqueue(new Mouth { Session = "t", FrameIndex = 0, Time = 0 });
        Check(q.TakeDue(10).FrameIndex == 0 && q.Count == 0, "a new session is due at once");

        // Resampler: 48 kHz → 16 kHz, split anywhere, same output; length ≈ n / 3.
        var sine = new float[4800];
        for (int i = 0; i < sine.Length; i++) sine[i] = (float)Math.Sin(2 * Math.PI * 200 * i / 48000.0);
        float[] whole = new Resampler(48000, 16000).Process(sine, 0, sine.Length);
        var r = new Resampler(48000, 16000);
        var parts = new List<float>();
        int[] cuts = { 0, 1, 7, 1000, 1001, 4800 };
        for (int k = 0; k + 1 < cuts.Length; k++) parts.AddRange(r.Process(sine, cuts[k], cuts[k + 1] - cuts[k]));
        bool same = parts.Count == whole.Length;
        for (int i = 0; same && i < whole.Length; i++) same = parts[i] == whole[i];
        Check(same, "resampler output does not depend on chunking");
        Check(Math.Abs(whole.Length - 1600) <= 1, "resampler 48k→16k gives a third of the samples");
        double peak = 0;
        for (int i = 100; i < whole.Length; i++) peak = Math.Max(peak, Math.Abs(whole[i]));
        Check(peak > 0.95 && peak <= 1.0, "a 200 Hz tone survives resampling");
        Check(Pcm.PublishRate(44100) == 44100 && Pcm.PublishRate(11025) == 16000, "publish rate");
        byte[] s16 = Pcm.ToS16le(new float[] { 0f, 1f, -1f, 0.5f }, 0, 4);
        Check(s16[2] == 0xff && s16[3] == 0x7f && s16[4] == 0x00 && s16[5] == 0x80 && s16[7] == 0x40, "s16le clips and orders bytes");

        var open = new Mouth { Session = "s", Key = 2, LipHeight = 0.75 };
        Check(MouthShapes.Open(open) == 0.75 && MouthShapes.Oculus(open)["aa"] == 0.75
              && Math.Abs(MouthShapes.Oculus(open)["sil"] - 0.25) < 1e-12, "derived oculus");
        Check(MouthShapes.Arkit(open)["jawOpen"] == 0.75 && MouthShapes.Vrm(open)["A"] == 0.75, "derived arkit/vrm");
        var withSets = (Mouth)ServerMessage.Parse(
            "{\"type\":\"mouth\",\"session\":\"s\",\"frame\":1,\"time\":0.041667,\"sample\":666,\"key\":1,"
            + "\"lip_height\":0.5,\"oculus\":{\"ih\":0.7,\"sil\":0.3},\"arkit\":{\"mouthSmileLeft\":0.4},\"later\":[1]}");
        Check(MouthShapes.Oculus(withSets)["ih"] == 0.7 && MouthShapes.Oculus(withSets)["aa"] == 0.0, "oculus from the frame");
        Check(MouthShapes.Vrm(withSets)["I"] == 0.7 && MouthShapes.Vrm(withSets)["A"] == 0.0, "vrm from oculus");
        Check(MouthShapes.Arkit(withSets)["mouthSmileLeft"] == 0.4, "arkit from the frame");
        Check(MouthShapes.Oculus(withSets).Count == 15, "all 15 visemes");

        string[] bad =
        {
            "{\"type\":\"mouth\",\"session\":\"s\",\"time\":0.0,\"sample\":0}",
            "{\"type\":\"mouth\",\"session\":\"s\",\"frame\":\"1\",\"time\":0.0,\"sample\":0}",
            "{\"type\":\"nope\"}",
            "[1,2]",
            "{\"type\":\"mouth\",",
            "{\"type\":\"started\",\"v\":2}",
        };
        foreach (string t in bad)
        {
            string err = null;
            try { ServerMessage.Parse(t); } catch (ProtocolException e) { err = e.Message; }
            Check(err != null, "refused: " + t);
            Line("error", t, err);
        }
        Check(Json.Serialize(Json.Parse("{\"a\":[1,2.5,\"x\\n\\u00e9\",true,null]}")) == "{\"a\":[1,2.5,\"x\\n\u00e9\",true,null]}", "json round trip");
        return 0;
    }
}
