@tool
extends EditorPlugin
## Registers nothing by hand: LipstreamClient and LipstreamMouth are global classes
## (class_name), so they appear in the "Add Node" dialog once the addon is enabled.


func _enter_tree() -> void:
	pass


func _exit_tree() -> void:
	pass
