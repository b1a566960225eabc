// Swaps three key images (0 closed, 1 partly open, 2 open) on a SpriteRenderer or a UI
// Image as mouth states become due. NOT compiled in this repository's CI (needs UnityEngine).
using Lipstream;
using UnityEngine;
using UnityEngine.UI;

namespace Lipstream.Unity
{
    [AddComponentMenu("Lipstream/Lipstream Sprite Mouth")]
    public sealed class LipstreamSpriteMouth : MonoBehaviour
    {
        public LipstreamSource source;
        public Sprite closed;
        public Sprite partlyOpen;
        public Sprite open;
        [Tooltip("Target sprite renderer (or leave empty and set image)")]
        public SpriteRenderer spriteRenderer;
        public Image image;

        void OnEnable()
        {
            if (source == null) source = GetComponentInParent<LipstreamSource>();
            if (spriteRenderer == null && image == null)
            {
                spriteRenderer = GetComponent<SpriteRenderer>();
                image = GetComponent<Image>();
            }
            if (source != null) source.MouthChanged += OnMouth;
            Show(closed);
        }

        void OnDisable()
        {
            if (source != null) source.MouthChanged -= OnMouth;
        }

        void OnMouth(Mouth m)
        {
            int key = m.Key.HasValue ? m.Key.Value : (MouthShapes.Open(m) > 0.66 ? 2 : MouthShapes.Open(m) > 0.33 ? 1 : 0);
            Show(key == 2 ? open : key == 1 ? partlyOpen : closed);
        }

        void Show(Sprite s)
        {
            if (spriteRenderer != null) spriteRenderer.sprite = s;
            if (image != null) image.sprite = s;
        }
    }
}
