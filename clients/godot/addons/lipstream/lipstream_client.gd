class_name LipstreamClient
extends Node
## Client of a lipstream service (wire protocol v1, PROTOCOL.md) on Godot's WebSocketPeer.
##
## Subscribes to a room, or publishes the microphone (AudioEffectCapture → mono →
## resampled → s16le), and emits [signal mouth_state] once per mouth state when it is due
## on its audio clock. Uses the JSON output format, so no msgpack is needed.
## Reconnects with capped exponential backoff.
##
## Theory of operation: everything runs in [method _process] on the main thread.
## [method WebSocketPeer.poll] moves bytes; each text packet is one JSON message.
## Mouth states go into a bounded queue; the first state of a session anchors its audio
## time to the wall clock, and each later one is emitted at
## anchor + (time - first time) + [member delay_s] (at once if it arrives late).

signal mouth_state(frame: Dictionary, audio_time: float)
signal started(info: Dictionary)
signal subscribed(info: Dictionary)
signal ended(info: Dictionary)
signal dropped(count: int, total: int)
signal failed(code: String, message: String)
signal state_changed(state: int)

enum Mode { SUBSCRIBE, PUBLISH_MICROPHONE }
enum State { IDLE, CONNECTING, OPEN, RECONNECTING, ENDED, FAILED, STOPPED }

## Server message types this client handles (checked against protocol/examples/).
const SERVER_TYPES := ["started", "mouth", "mouths", "dropped", "ended", "error", "subscribed"]
## Error codes after which reconnecting would get the same answer.
const RETRY_CODES := ["capacity", "idle_timeout", "internal"]
## Sample rates the service takes (PROTOCOL.md §Start).
const SAMPLE_RATES := [8000, 16000, 22050, 24000, 32000, 44100, 48000]
const MAX_QUEUE := 256

@export var url: String = "ws://127.0.0.1:8765"
@export var room: String = ""
@export var token: String = ""
@export var mode: Mode = Mode.SUBSCRIBE
@export var autostart: bool = true
## Publishers: frames per second asked of the server.
@export var fps: int = 24
## Publishers: rate sent to the server (resampled from the mix rate); 0 = the mix rate.
@export var publish_sample_rate: int = 16000
## Publishers: audio bus holding the AudioEffectCapture (created, muted, if missing).
@export var capture_bus: String = "LipstreamRecord"
## Publishers: engine settings sent as [code]start.tuning[/code] (PROTOCOL.md §Tuning),
## by name: [code]{"tau1": 0.03, "smoothing": 9}[/code]. Values are numbers, bools or
## strings; the server checks each one and refuses a bad one with bad_settings. Empty:
## the engine defaults, and no "tuning" field at all (servers from before it refuse it).
@export var tuning: Dictionary = {}
## Publishers: ask for one [code]mouths[/code] message per audio message instead of one
## [code]mouth[/code] per frame (PROTOCOL.md §Mouths): fewer messages, the same frames and
## the same [signal mouth_state]s. Servers from before it refuse it (malformed).
@export var mouths: bool = false
## Extra delay (s) before a state is emitted, to line up with audio played back later.
@export var delay_s: float = 0.0
@export var backoff_initial_s: float = 0.5
@export var backoff_max_s: float = 10.0

var state: State = State.IDLE
var last_started: Dictionary = {}
## [code]tuning[/code] of [member last_started]: every engine setting in effect for that
## session, by name, as the server sent it (numbers arrive as floats). Empty until a
## [code]started[/code] arrives, or if the server sends no tuning (servers from before it).
var last_tuning: Dictionary = {}

var _ws: WebSocketPeer = null
var _backoff_s: float = 0.5
var _retry_at_s: float = 0.0
var _sent_start: bool = false
var _end_requested: bool = false
var _queue: Array[Dictionary] = []
var _anchor_session: String = ""
var _anchor_wall_s: float = 0.0
var _anchor_audio_s: float = 0.0
var _capture: AudioEffectCapture = null
var _mic_player: AudioStreamPlayer = null
var _rs: Dictionary = {}


func _ready() -> void:
	if autostart:
		start()


func _exit_tree() -> void:
	stop()


## Connect (subscribe, or start publishing the microphone).
func start() -> void:
	_backoff_s = backoff_initial_s
	_end_requested = false
	if mode == Mode.PUBLISH_MICROPHONE:
		_setup_microphone()
	_connect()


## Close the connection for good.
func stop() -> void:
	if _ws != null:
		_ws.close(1000, "")
	_ws = null
	if _mic_player != null:
		_mic_player.stop()
	_set_state(State.STOPPED)


## Publishers: no more audio; the server sends the last frames and "ended".
func end_stream() -> void:
	if mode != Mode.PUBLISH_MICROPHONE or _end_requested:
		return
	_end_requested = true
	if _ws != null and _ws.get_ready_state() == WebSocketPeer.STATE_OPEN:
		_ws.send_text(JSON.stringify({"type": "end"}))


## Publishers: send mono samples in [-1, 1] at the mix rate (the microphone path does this).
func push_samples(samples: PackedFloat32Array) -> void:
	if _ws == null or _ws.get_ready_state() != WebSocketPeer.STATE_OPEN or _end_requested:
		return
	var out := _resample(samples)
	if out.size() > 0:
		_ws.send(to_s16le(out))


## The `start` message this client sends (PROTOCOL.md §Start). "outputs" is left out,
## so the server sends every per-frame field it has (key, lip_height, viseme, oculus, arkit, ...).
## "tuning" is there only when [member tuning] has entries.
func start_message() -> Dictionary:
	var msg := {
		"type": "start",
		"v": 1,
		"sample_rate": _publish_rate(),
		"encoding": "s16le",
		"fps": fps,
		"lookahead_ms": null,
		"gender": "auto",
		"filter": "streaming",
		"format": "json",
	}
	if not tuning.is_empty():
		msg["tuning"] = tuning_message(tuning)
	if mouths:
		msg["mouths"] = true
	return msg


## [member tuning] as sent: String keys, and whole floats as ints. Godot's JSON reads every
## number as a float, so a value copied from [member last_tuning] is one (smoothing 9.0,
## horizon 0.0), and JSON.stringify writes some whole floats as floats (0.0 as "0.0"),
## which integer settings refuse. The server takes an int wherever it takes a float.
static func tuning_message(settings: Dictionary) -> Dictionary:
	var out := {}
	for key in settings:
		var value: Variant = settings[key]
		if typeof(value) == TYPE_FLOAT and absf(value) < 1e15 and value == roundf(value):
			value = int(value)
		out[str(key)] = value
	return out


## The endpoint URL: /v1/publish or /v1/subscribe with room, format and token.
func endpoint() -> String:
	var base := url.rstrip("/")
	var path := "/v1/publish" if mode == Mode.PUBLISH_MICROPHONE else "/v1/subscribe"
	var query: Array[String] = []
	if room != "":
		query.append("room=" + room.uri_encode())
	if mode == Mode.SUBSCRIBE:
		query.append("format=json")
	if token != "":
		query.append("token=" + token.uri_encode())
	return base + path + ("?" + "&".join(query) if query.size() > 0 else "")


## Floats in [-1, 1] → int16 little-endian bytes (clipped).
static func to_s16le(samples: PackedFloat32Array) -> PackedByteArray:
	var b := PackedByteArray()
	b.resize(samples.size() * 2)
	for i in samples.size():
		var v := clampi(roundi(samples[i] * 32768.0), -32768, 32767)
		b.encode_s16(2 * i, v)
	return b


func _process(_delta: float) -> void:
	var now := Time.get_ticks_msec() / 1000.0
	if state == State.RECONNECTING and now >= _retry_at_s:
		_connect()
	if _ws != null:
		_poll()
	if _capture != null and state == State.OPEN:
		_pump_microphone()
	_emit_due(now)


func _set_state(s: State) -> void:
	if s == state:
		return
	state = s
	state_changed.emit(s)


func _connect() -> void:
	_ws = WebSocketPeer.new()
	_ws.inbound_buffer_size = 1 << 20
	_sent_start = false
	_set_state(State.CONNECTING)
	if _ws.connect_to_url(endpoint()) != OK:
		_retry()


func _retry() -> void:
	_ws = null
	if _end_requested:
		_set_state(State.STOPPED)
		return
	_set_state(State.RECONNECTING)
	_retry_at_s = Time.get_ticks_msec() / 1000.0 + _backoff_s
	_backoff_s = minf(_backoff_s * 2.0, backoff_max_s)


func _poll() -> void:
	_ws.poll()
	var ready := _ws.get_ready_state()
	if ready == WebSocketPeer.STATE_OPEN and not _sent_start and mode == Mode.PUBLISH_MICROPHONE:
		_ws.send_text(JSON.stringify(start_message()))
		_sent_start = true
	while _ws != null and _ws.get_available_packet_count() > 0:
		var pkt := _ws.get_packet()
		if not _ws.was_string_packet():
			_fail("client", "server sent a binary (msgpack) message; this client asks for json")
			return
		_handle(pkt.get_string_from_utf8())
	if _ws != null and _ws.get_ready_state() == WebSocketPeer.STATE_CLOSED:
		if state == State.ENDED or state == State.FAILED:
			_ws = null
		else:
			_retry()


func _handle(text: String) -> void:
	var msg: Variant = JSON.parse_string(text)
	if typeof(msg) != TYPE_DICTIONARY or not msg.has("type"):
		_fail("client", "server sent an invalid message")
		return
	match msg["type"]:
		"mouth":
			_queue.append(msg)
			if _queue.size() > MAX_QUEUE:
				_queue.pop_front()
		"mouths":
			# Each frame queued as the mouth message it stands for.
			for frame in msg["frames"]:
				var one: Dictionary = frame.duplicate()
				one["type"] = "mouth"
				one["session"] = msg["session"]
				_queue.append(one)
				if _queue.size() > MAX_QUEUE:
					_queue.pop_front()
		"started":
			last_started = msg
			last_tuning = msg.get("tuning", {})
			_backoff_s = backoff_initial_s
			_set_state(State.OPEN)
			started.emit(msg)
		"subscribed":
			_backoff_s = backoff_initial_s
			_set_state(State.OPEN)
			subscribed.emit(msg)
		"dropped":
			dropped.emit(int(msg["count"]), int(msg["total"]))
		"ended":
			ended.emit(msg)
			if mode == Mode.PUBLISH_MICROPHONE and _end_requested and msg["reason"] == "end":
				_set_state(State.ENDED)
		"error":
			failed.emit(str(msg["code"]), str(msg["message"]))
			if not RETRY_CODES.has(msg["code"]):
				_set_state(State.FAILED)


func _fail(code: String, message: String) -> void:
	failed.emit(code, message)
	_set_state(State.FAILED)
	if _ws != null:
		_ws.close(1002, "")
	_ws = null


func _emit_due(now: float) -> void:
	while _queue.size() > 0:
		var head: Dictionary = _queue[0]
		var session := str(head["session"])
		var t := float(head["time"])
		if session != _anchor_session:
			_anchor_session = session
			_anchor_wall_s = now
			_anchor_audio_s = t
		if _anchor_wall_s + (t - _anchor_audio_s) + delay_s > now:
			return
		_queue.pop_front()
		mouth_state.emit(head, t)


func _publish_rate() -> int:
	var mix := int(AudioServer.get_mix_rate())
	var want := publish_sample_rate if publish_sample_rate > 0 else mix
	return want if SAMPLE_RATES.has(want) else 16000


func _setup_microphone() -> void:
	var idx := AudioServer.get_bus_index(capture_bus)
	if idx == -1:
		AudioServer.add_bus()
		idx = AudioServer.bus_count - 1
		AudioServer.set_bus_name(idx, capture_bus)
		# Muted like Godot's own mic-record demo: captured, not played back.
		AudioServer.set_bus_mute(idx, true)
	for i in AudioServer.get_bus_effect_count(idx):
		var fx := AudioServer.get_bus_effect(idx, i)
		if fx is AudioEffectCapture:
			_capture = fx as AudioEffectCapture
	if _capture == null:
		_capture = AudioEffectCapture.new()
		AudioServer.add_bus_effect(idx, _capture)
	if _mic_player == null:
		_mic_player = AudioStreamPlayer.new()
		_mic_player.stream = AudioStreamMicrophone.new()
		_mic_player.bus = capture_bus
		add_child(_mic_player)
	_mic_player.play()
	var rate := float(AudioServer.get_mix_rate())
	var step := rate / float(_publish_rate())
	var taps := maxi(1, int(floor(step)))
	var ring := PackedFloat32Array()
	ring.resize(taps)
	_rs = {"step": step, "taps": taps, "ring": ring, "i": 0, "sum": 0.0, "pos": 0.0, "prev": null}


func _pump_microphone() -> void:
	var n := _capture.get_frames_available()
	if n <= 0:
		return
	var stereo := _capture.get_buffer(n)
	var mono := PackedFloat32Array()
	mono.resize(stereo.size())
	for i in stereo.size():
		mono[i] = (stereo[i].x + stereo[i].y) * 0.5
	push_samples(mono)


## Streaming resampler: causal moving average (when downsampling) + linear interpolation.
## The same algorithm as the Unity core's Resampler; output independent of chunking.
func _resample(x: PackedFloat32Array) -> PackedFloat32Array:
	if _rs.is_empty() or is_equal_approx(float(_rs["step"]), 1.0):
		return x
	var out := PackedFloat32Array()
	var step: float = _rs["step"]
	var taps: int = _rs["taps"]
	var ring: PackedFloat32Array = _rs["ring"]
	var ri: int = _rs["i"]
	var total: float = _rs["sum"]
	var pos: float = _rs["pos"]
	var prev: Variant = _rs["prev"]
	for s in x:
		total += s - ring[ri]
		ring[ri] = s
		ri = (ri + 1) % taps
		var cur := total / taps
		if prev == null:
			prev = cur
			out.append(cur)
			pos = step
			continue
		while pos <= 1.0:
			out.append(prev + (cur - prev) * pos)
			pos += step
		pos -= 1.0
		prev = cur
	_rs["ring"] = ring
	_rs["i"] = ri
	_rs["sum"] = total
	_rs["pos"] = pos
	_rs["prev"] = prev
	return out
