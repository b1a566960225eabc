<?xml version="1.0" encoding="utf-8"?>
<rhubarbResult>
  <metadata>
    <soundFile>/audio/hello.wav</soundFile>
    <duration>1.01</duration>
  </metadata>
  <mouthCues>
    <mouthCue start="0.00" end="0.13">F</mouthCue>
    <mouthCue start="0.13" end="0.33">X</mouthCue>
    <mouthCue start="0.33" end="0.54">C</mouthCue>
    <mouthCue start="0.54" end="0.63">A</mouthCue>
    <mouthCue start="0.63" end="0.71">X</mouthCue>
    <mouthCue start="0.71" end="0.79">C</mouthCue>
    <mouthCue start="0.79" end="1.01">X</mouthCue>
  </mouthCues>
</rhubarbResult>
