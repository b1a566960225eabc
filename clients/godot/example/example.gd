extends Node2D
## lipstream example: a drawn mouth that follows a room (or your microphone).
## Run a server (`lipstream serve`), publish into the room
## (`lipstream stream speech.wav --room stage-1 --realtime`), then run this scene.
## Set PUBLISH to true to lip-sync your own microphone instead
## (Project Settings → Audio → Driver → Enable Input must be on; it is in this project).

const URL := "ws://127.0.0.1:8765"
const ROOM := "stage-1"
const PUBLISH := false
## Engine settings of the published session (PROTOCOL.md §Tuning), e.g. {"smoothing": 9};
## empty = the engine defaults.
const TUNING := {}

var _label: Label


func _ready() -> void:
	var client := LipstreamClient.new()
	client.url = URL
	client.room = ROOM
	if PUBLISH:
		client.mode = LipstreamClient.Mode.PUBLISH_MICROPHONE
		client.tuning = TUNING.duplicate()
	add_child(client)

	var sprite := Sprite2D.new()
	sprite.position = Vector2(320, 240)
	add_child(sprite)

	var mouth := LipstreamMouth.new()
	mouth.client = client
	mouth.target = sprite
	mouth.closed_texture = _mouth_texture(0.08)
	mouth.partly_open_texture = _mouth_texture(0.35)
	mouth.open_texture = _mouth_texture(0.8)
	add_child(mouth)

	_label = Label.new()
	_label.position = Vector2(16, 16)
	add_child(_label)
	client.mouth_state.connect(_on_mouth_state)
	client.state_changed.connect(_on_state_changed)
	client.started.connect(_on_started)
	client.failed.connect(_on_failed)


func _on_mouth_state(frame: Dictionary, audio_time: float) -> void:
	_label.text = "frame %d  t=%.3f s  key=%d  lip_height=%.2f" % [
		int(frame["frame"]), audio_time, int(frame.get("key", 0)), float(frame.get("lip_height", 0.0))
	]


func _on_started(info: Dictionary) -> void:
	var tuning: Dictionary = info.get("tuning", {})
	print("lipstream: session ", info["session"], " smoothing=", tuning.get("smoothing"))


func _on_failed(code: String, message: String) -> void:
	push_warning("lipstream: " + code + ": " + message)


func _on_state_changed(state: int) -> void:
	print("lipstream: ", LipstreamClient.State.keys()[state])


## A red ellipse of the given openness (height / width) on a transparent 128×96 image.
func _mouth_texture(openness: float) -> Texture2D:
	var img := Image.create(128, 96, false, Image.FORMAT_RGBA8)
	var ry := maxf(2.0, 44.0 * openness)
	for y in 96:
		for x in 128:
			var dx := (x - 64.0) / 60.0
			var dy := (y - 48.0) / ry
			if dx * dx + dy * dy <= 1.0:
				img.set_pixel(x, y, Color(0.55, 0.05, 0.1))
	return ImageTexture.create_from_image(img)
