// Drives a SkinnedMeshRenderer's blendshapes from mouth states: Oculus/OpenXR 15 visemes
// (Ready Player Me: prefix "viseme_"), ARKit mouth shapes, or the VRM vowels A I U E O.
// Shapes the mesh does not have are skipped. NOT compiled in this repository's CI.
using System.Collections.Generic;
using Lipstream;
using UnityEngine;

namespace Lipstream.Unity
{
    [AddComponentMenu("Lipstream/Lipstream Blendshape Mouth")]
    public sealed class LipstreamBlendshapeMouth : MonoBehaviour
    {
        public enum ShapeSet { Oculus, Arkit, Vrm }

        public LipstreamSource source;
        public SkinnedMeshRenderer meshRenderer;
        public ShapeSet shapeSet = ShapeSet.Oculus;
        [Tooltip("Prepended to every shape name, e.g. \"viseme_\" for Ready Player Me avatars")]
        public string namePrefix = "";
        [Tooltip("Blendshape weight at 1.0 (Unity blendshapes usually run 0..100)")]
        public float maxWeight = 100f;
        [Tooltip("Per-second approach rate towards the target weights (0 = jump)")]
        public float smoothing = 30f;

        readonly Dictionary<string, int> index = new Dictionary<string, int>();
        Dictionary<string, double> target = new Dictionary<string, double>();
        readonly Dictionary<int, float> current = new Dictionary<int, float>();

        void OnEnable()
        {
            if (source == null) source = GetComponentInParent<LipstreamSource>();
            if (meshRenderer == null) meshRenderer = GetComponent<SkinnedMeshRenderer>();
            index.Clear();
            if (meshRenderer != null && meshRenderer.sharedMesh != null)
            {
                Mesh mesh = meshRenderer.sharedMesh;
                for (int i = 0; i < mesh.blendShapeCount; i++) index[mesh.GetBlendShapeName(i)] = i;
            }
            if (source != null) source.MouthChanged += OnMouth;
        }

        void OnDisable()
        {
            if (source != null) source.MouthChanged -= OnMouth;
        }

        void OnMouth(Mouth m)
        {
            switch (shapeSet)
            {
                case ShapeSet.Arkit: target = MouthShapes.Arkit(m); break;
                case ShapeSet.Vrm: target = MouthShapes.Vrm(m); break;
                default: target = MouthShapes.Oculus(m); break;
            }
        }

        void Update()
        {
            if (meshRenderer == null) return;
            float k = smoothing <= 0f ? 1f : 1f - Mathf.Exp(-smoothing * Time.deltaTime);
            foreach (var e in target)
            {
                int i;
                if (!index.TryGetValue(namePrefix + e.Key, out i)) continue;
                float cur;
                current.TryGetValue(i, out cur);
                cur += ((float)e.Value * maxWeight - cur) * k;
                current[i] = cur;
                meshRenderer.SetBlendShapeWeight(i, cur);
            }
        }
    }
}
