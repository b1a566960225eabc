// Engine settings for start.tuning (PROTOCOL.md §Tuning) as plain serialisable fields, so
// that Unity's inspector shows and saves them (LipstreamSource.tuning) with no engine
// reference in this core. Each setting has an override toggle next to its value: only
// the toggled ones are sent, and with none toggled ToDictionary() is null and the start
// message has no "tuning" field, so it suits servers from before tuning too. The values
// start at the engine's defaults for the streaming filter (service/lipstream/core/
// params.py; tests/clients/test_unity.py checks that they agree). The server checks each
// range and answers bad_settings naming the key and value; this class does not repeat
// those checks. Names the engine adds later go in `extra`, as NAME and VALUE text.
using System;
using System.Collections.Generic;

namespace Lipstream
{
    /// <summary>tuning.power: "adaptive" (to the noise floor) or "fixed" (the paper's 1e4).</summary>
    public enum PowerMode { Adaptive, Fixed }

    /// <summary>tuning.quantiser: "eq5" (the paper's Eq. 5) or "level" (capped by absolute levels).</summary>
    public enum Quantiser { Eq5, Level }

    /// <summary>tuning.keys: "levels" (the drawing from what each frame is) or "peaks" (one opening per ELT peak).</summary>
    public enum KeyMode { Levels, Peaks }

    /// <summary>One tuning setting by name, with its value as text (see <see cref="TuningSettings.ParseValue"/>).</summary>
    [Serializable]
    public sealed class TuningEntry
    {
        public string name = "";
        public string value = "";

        public TuningEntry() { }

        public TuningEntry(string name, string value)
        {
            this.name = name;
            this.value = value;
        }
    }

    /// <summary>The <c>start.tuning</c> object as override toggles and values (PROTOCOL.md §Tuning).</summary>
    [Serializable]
    public sealed class TuningSettings
    {
        // Analysis (params.py D1): LPC on a band-limited spectrum.
        public bool overrideLpcCutoffHz;
        /// <summary>lpc_cutoff_hz, 2000..8000 (capped at half the sample rate by the server).</summary>
        public double lpcCutoffHz = 5000.0;
        public bool overrideLpcOrder;
        /// <summary>lpc_order, an integer in 4..40.</summary>
        public int lpcOrder = 12;

        // Power classification (D2).
        public bool overridePower;
        public PowerMode power = PowerMode.Adaptive;
        public bool overridePowerThreshold;
        /// <summary>power_threshold, mean square of int16 amplitude, > 0.</summary>
        public double powerThreshold = 10000.0;

        // Paper §3.1.
        public bool overrideAlpha;
        /// <summary>alpha, consonant height factor, 0..1.</summary>
        public double alpha = 0.5;
        public bool overrideDecay;
        /// <summary>decay per frame when voiceless, 0..1.</summary>
        public double decay = 0.5;
        public bool overrideSmoothing;
        /// <summary>smoothing, an odd integer in 1..15 (frames at 100 Hz).</summary>
        public int smoothing = 5;

        // Paper §3.2, Eq. 3 and 4.
        public bool overrideTau1;
        /// <summary>tau1, 0..1.</summary>
        public double tau1 = 0.01;
        public bool overrideTau2;
        /// <summary>tau2, 0..1.</summary>
        public double tau2 = 0.02;

        // Departures of lipstream's filter (D4..D9).
        public bool overrideClosureDetect;
        public bool closureDetect = true;
        // D11: closures heard in the audio close (and keep open) key images.
        public bool overrideLabialClosure;
        public bool labialClosure = true;
        public bool overrideValleyKeys;
        public bool valleyKeys = true;
        public bool overrideMinValleyDepth;
        /// <summary>min_valley_depth, 0..1.</summary>
        public double minValleyDepth = 0.08;
        public bool overrideValleyCloseBelow;
        /// <summary>valley_close_below, 0..1.</summary>
        public double valleyCloseBelow = 1.0;
        public bool overrideCausalEmphasis;
        public bool causalEmphasis = true;
        public bool overrideKeys;
        public KeyMode keys = KeyMode.Levels;
        public bool overrideQuantiser;
        public Quantiser quantiser = Quantiser.Eq5;
        public bool overridePartLevel;
        /// <summary>part_level, 0..1.</summary>
        public double partLevel = 0.25;
        public bool overrideOpenLevel;
        /// <summary>open_level, 0..1.</summary>
        public double openLevel = 0.6;
        public bool overrideCloseValleyDepth;
        /// <summary>close_valley_depth, 0..1.</summary>
        public double closeValleyDepth = 0.25;
        public bool overrideDisk;
        /// <summary>disk, key-frame spacing at 24 fps, an integer in 1..12.</summary>
        public int disk = 5;
        public bool overrideHorizon;
        /// <summary>horizon, frames past t that dilation may use, an integer in 0..12 (0 = unbounded).</summary>
        public int horizon = 1;

        /// <summary>Further settings by name, for names this client has no field for.
        /// Added after the fields above, so an entry wins over a field of the same name.
        /// Entries with an empty name are skipped.</summary>
        public List<TuningEntry> extra = new List<TuningEntry>();

        /// <summary>The <c>start.tuning</c> object: the overridden settings and the named
        /// <see cref="extra"/> entries; null when there are none (no "tuning" field).
        /// Integer settings are ints, the others doubles, bools or strings.</summary>
        public Dictionary<string, object> ToDictionary()
        {
            var d = new Dictionary<string, object>();
            if (overrideLpcCutoffHz) d["lpc_cutoff_hz"] = lpcCutoffHz;
            if (overrideLpcOrder) d["lpc_order"] = lpcOrder;
            if (overridePower) d["power"] = power == PowerMode.Fixed ? "fixed" : "adaptive";
            if (overridePowerThreshold) d["power_threshold"] = powerThreshold;
            if (overrideAlpha) d["alpha"] = alpha;
            if (overrideDecay) d["decay"] = decay;
            if (overrideSmoothing) d["smoothing"] = smoothing;
            if (overrideTau1) d["tau1"] = tau1;
            if (overrideTau2) d["tau2"] = tau2;
            if (overrideClosureDetect) d["closure_detect"] = closureDetect;
            if (overrideLabialClosure) d["labial_closure"] = labialClosure;
            if (overrideValleyKeys) d["valley_keys"] = valleyKeys;
            if (overrideMinValleyDepth) d["min_valley_depth"] = minValleyDepth;
            if (overrideValleyCloseBelow) d["valley_close_below"] = valleyCloseBelow;
            if (overrideCausalEmphasis) d["causal_emphasis"] = causalEmphasis;
            if (overrideKeys) d["keys"] = keys == KeyMode.Peaks ? "peaks" : "levels";
            if (overrideQuantiser) d["quantiser"] = quantiser == Quantiser.Level ? "level" : "eq5";
            if (overridePartLevel) d["part_level"] = partLevel;
            if (overrideOpenLevel) d["open_level"] = openLevel;
            if (overrideCloseValleyDepth) d["close_valley_depth"] = closeValleyDepth;
            if (overrideDisk) d["disk"] = disk;
            if (overrideHorizon) d["horizon"] = horizon;
            if (extra != null)
            {
                foreach (TuningEntry e in extra)
                {
                    string key = e == null || e.name == null ? "" : e.name.Trim();
                    if (key.Length > 0) d[key] = ParseValue(e.value);
                }
            }
            return d.Count > 0 ? d : null;
        }

        /// <summary>A tuning value from text, as <c>lipstream analyze --set NAME=VALUE</c>
        /// reads it: a JSON number, true/false or "string" becomes that value (long, double,
        /// bool, string); any other text stays the string it is (eq5).</summary>
        public static object ParseValue(string text)
        {
            if (text == null) return "";
            object v;
            try { v = Json.Parse(text); }
            catch (JsonException) { return text; }
            return v is long || v is double || v is bool || v is string ? v : text;
        }
    }
}
