class_name LipstreamMouth
extends Node
## Shows a [LipstreamClient]'s mouth states on a target node:
## [br]- a [Sprite2D] or [TextureRect]: swaps three key images (0 closed, 1 partly open, 2 open);
## [br]- a [MeshInstance3D]: drives blendshapes by name, Oculus/OpenXR 15 visemes
## (Ready Player Me: [member name_prefix] = "viseme_"), ARKit mouth shapes, or VRM vowels.
## [br]Weights come from the frame's "oculus"/"arkit" fields when the server sends them,
## otherwise from the mouth opening ("lip_height", else key / 2), as in the Unity package
## and `lipstream vmc`.

enum ShapeSet { OCULUS, ARKIT, VRM }

const OCULUS_VISEMES := [
	"sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou"
]
const ARKIT_SHAPES := [
	"jawOpen",
	"mouthClose",
	"mouthFunnel",
	"mouthPucker",
	"mouthStretchLeft",
	"mouthStretchRight",
	"mouthSmileLeft",
	"mouthSmileRight",
]
const VRM_VOWELS := ["A", "I", "U", "E", "O"]
const VRM_OCULUS := ["aa", "ih", "ou", "E", "oh"]

@export var client: LipstreamClient
## A Sprite2D, TextureRect or MeshInstance3D.
@export var target: Node
@export var closed_texture: Texture2D
@export var partly_open_texture: Texture2D
@export var open_texture: Texture2D
@export var shape_set: ShapeSet = ShapeSet.OCULUS
@export var name_prefix: String = ""
## Per-second approach rate towards the target weights (0 = jump).
@export var smoothing: float = 30.0

var _weights: Dictionary = {}
var _current: Dictionary = {}


func _ready() -> void:
	if client == null and get_parent() is LipstreamClient:
		client = get_parent()
	if client != null:
		client.mouth_state.connect(_on_mouth_state)
	show_key(0)


## Mouth opening 0..1: "lip_height" if present, else key / 2, else 0.
static func mouth_open(frame: Dictionary) -> float:
	if frame.has("lip_height"):
		return clampf(float(frame["lip_height"]), 0.0, 1.0)
	if frame.has("key"):
		return clampf(float(frame["key"]) / 2.0, 0.0, 1.0)
	return 0.0


## Key image 0, 1 or 2: "key" if present, else from the opening.
static func key_of(frame: Dictionary) -> int:
	if frame.has("key"):
		return int(frame["key"])
	var o := mouth_open(frame)
	return 2 if o > 0.66 else (1 if o > 0.33 else 0)


## All 15 Oculus visemes; derived: aa = open, sil = 1 - open.
static func oculus_weights(frame: Dictionary) -> Dictionary:
	var w := {}
	for v in OCULUS_VISEMES:
		w[v] = 0.0
	if frame.get("oculus") is Dictionary:
		for k in frame["oculus"]:
			w[k] = clampf(float(frame["oculus"][k]), 0.0, 1.0)
		return w
	var o := mouth_open(frame)
	w["aa"] = o
	w["sil"] = 1.0 - o
	return w


## ARKit mouth blendshapes; derived: jawOpen = open.
static func arkit_weights(frame: Dictionary) -> Dictionary:
	var w := {}
	for v in ARKIT_SHAPES:
		w[v] = 0.0
	if frame.get("arkit") is Dictionary:
		for k in frame["arkit"]:
			w[k] = clampf(float(frame["arkit"][k]), 0.0, 1.0)
		return w
	w["jawOpen"] = mouth_open(frame)
	return w


## VRM vowels A I U E O from the Oculus visemes; derived: A = open.
static func vrm_weights(frame: Dictionary) -> Dictionary:
	var w := {}
	var oculus: Variant = frame.get("oculus")
	for i in VRM_VOWELS.size():
		var x := 0.0
		if oculus is Dictionary:
			x = clampf(float(oculus.get(VRM_OCULUS[i], 0.0)), 0.0, 1.0)
		w[VRM_VOWELS[i]] = x
	if not oculus is Dictionary:
		w["A"] = mouth_open(frame)
	return w


## Put key image 0, 1 or 2 on a Sprite2D / TextureRect target.
func show_key(key: int) -> void:
	var tex := open_texture if key == 2 else (partly_open_texture if key == 1 else closed_texture)
	if target is Sprite2D:
		(target as Sprite2D).texture = tex
	elif target is TextureRect:
		(target as TextureRect).texture = tex


func _on_mouth_state(frame: Dictionary, _audio_time: float) -> void:
	if target is MeshInstance3D:
		match shape_set:
			ShapeSet.ARKIT:
				_weights = arkit_weights(frame)
			ShapeSet.VRM:
				_weights = vrm_weights(frame)
			_:
				_weights = oculus_weights(frame)
	else:
		show_key(key_of(frame))


func _process(delta: float) -> void:
	if not target is MeshInstance3D or _weights.is_empty():
		return
	var mesh := target as MeshInstance3D
	var k := 1.0 if smoothing <= 0.0 else 1.0 - exp(-smoothing * delta)
	for shape in _weights:
		var idx := mesh.find_blend_shape_by_name(StringName(name_prefix + shape))
		if idx < 0:
			continue
		var cur: float = _current.get(shape, 0.0)
		cur += (float(_weights[shape]) - cur) * k
		_current[shape] = cur
		mesh.set_blend_shape_value(idx, cur)
