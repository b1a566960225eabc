// Mouth state → the weights that rigs expect: Oculus/OpenXR 15 visemes, ARKit mouth
// blendshapes, and the five VRM vowels. When the server sends "oculus"/"arkit" weights
// (PROTOCOL.md: later engine outputs) they are used as they are; until then they are
// derived from the mouth opening alone (lip_height, else key / 2), the same rule as the
// Godot addon and `lipstream vmc`.
using System.Collections.Generic;

namespace Lipstream
{
    public static class MouthShapes
    {
        /// <summary>Oculus/OpenXR viseme names, in their standard order.</summary>
        public static readonly string[] OculusVisemes =
            { "sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou" };

        /// <summary>The ARKit blendshapes lipstream drives (mouth only).</summary>
        public static readonly string[] ArkitShapes =
        {
            "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker",
            "mouthStretchLeft", "mouthStretchRight", "mouthSmileLeft", "mouthSmileRight",
        };

        /// <summary>VRM vowels (VRM 0.x names) and the Oculus viseme each one takes its weight from.</summary>
        public static readonly string[] VrmVowels = { "A", "I", "U", "E", "O" };
        static readonly string[] VrmOculus = { "aa", "ih", "ou", "E", "oh" };

        static double Clip(double x) { return x > 1.0 ? 1.0 : (x > 0.0 ? x : 0.0); }

        /// <summary>Mouth opening 0..1: lip_height if sent, else key / 2, else 0.</summary>
        public static double Open(Mouth m)
        {
            if (m.LipHeight.HasValue) return Clip(m.LipHeight.Value);
            if (m.Key.HasValue) return Clip(m.Key.Value / 2.0);
            return 0.0;
        }

        /// <summary>All 15 Oculus visemes (missing ones 0). Derived: aa = open, sil = 1 - open.</summary>
        public static Dictionary<string, double> Oculus(Mouth m)
        {
            var w = new Dictionary<string, double>();
            foreach (string v in OculusVisemes) w[v] = 0.0;
            if (m.Oculus != null)
            {
                foreach (var e in m.Oculus) w[e.Key] = Clip(e.Value);
                return w;
            }
            double open = Open(m);
            w["aa"] = open;
            w["sil"] = 1.0 - open;
            return w;
        }

        /// <summary>ARKit mouth blendshapes (missing ones 0). Derived: jawOpen = open.</summary>
        public static Dictionary<string, double> Arkit(Mouth m)
        {
            var w = new Dictionary<string, double>();
            foreach (string v in ArkitShapes) w[v] = 0.0;
            if (m.Arkit != null)
            {
                foreach (var e in m.Arkit) w[e.Key] = Clip(e.Value);
                return w;
            }
            w["jawOpen"] = Open(m);
            return w;
        }

        /// <summary>VRM vowels A I U E O from the Oculus visemes; derived: A = open.</summary>
        public static Dictionary<string, double> Vrm(Mouth m)
        {
            var w = new Dictionary<string, double>();
            for (int i = 0; i < VrmVowels.Length; i++)
            {
                double x = 0.0;
                if (m.Oculus != null) m.Oculus.TryGetValue(VrmOculus[i], out x);
                w[VrmVowels[i]] = Clip(x);
            }
            if (m.Oculus == null) w["A"] = Open(m);
            return w;
        }
    }
}
