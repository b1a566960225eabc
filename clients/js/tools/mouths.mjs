// The default drawings: a face, three key images and the eight viseme shapes (+ silent),
// as small SVGs of the same 200×120 box so they swap in place (as animators' PNGs do).

const LIP = "#b8474f";
const LIP_DARK = "#8c2f37";
const INSIDE = "#3b0d14";
const TEETH = "#fbf7ef";
const TONGUE = "#d86a74";

/**
 * One mouth: width w and opening height h (px in a 200×120 box), `teeth` 0..1 (how much
 * of the opening the upper teeth cover), `round` 0..1 (rounder corners, pursed lips).
 */
function mouth({ w, h, teeth = 0.3, round = 0, title }) {
  const cx = 100;
  const cy = 60;
  const lip = 9 + 6 * round; // lip thickness
  const hw = w / 2;
  let body;
  if (h < 3) {
    // Closed: two lips meeting on a gently curved line.
    const y = cy;
    body = `
  <path d="M${cx - hw},${y} Q${cx - hw / 2},${y - lip - 4} ${cx},${y - lip + 2} Q${cx + hw / 2},${y - lip - 4} ${cx + hw},${y} Z" fill="${LIP}"/>
  <path d="M${cx - hw},${y} Q${cx},${y + lip + 10} ${cx + hw},${y} Z" fill="${LIP_DARK}"/>
  <path d="M${cx - hw},${y} Q${cx},${y + 3} ${cx + hw},${y}" stroke="${INSIDE}" stroke-width="3" fill="none" stroke-linecap="round"/>`;
  } else {
    const ox = hw - lip * (0.6 + 0.6 * round); // opening half-width
    const oy = h / 2;
    const k = 0.55 + 0.45 * round; // corner roundness of the opening
    const open = `M${cx - ox},${cy} C${cx - ox},${cy - oy * k} ${cx - ox * k},${cy - oy} ${cx},${cy - oy} C${cx + ox * k},${cy - oy} ${cx + ox},${cy - oy * k} ${cx + ox},${cy} C${cx + ox},${cy + oy * k} ${cx + ox * k},${cy + oy} ${cx},${cy + oy} C${cx - ox * k},${cy + oy} ${cx - ox},${cy + oy * k} ${cx - ox},${cy} Z`;
    const lx = hw;
    const ly = oy + lip;
    const outer = `M${cx - lx},${cy} C${cx - lx},${cy - ly * k} ${cx - lx * 0.5},${cy - ly - 2} ${cx},${cy - ly + 3} C${cx + lx * 0.5},${cy - ly - 2} ${cx + lx},${cy - ly * k} ${cx + lx},${cy} C${cx + lx},${cy + ly * k} ${cx + lx * k},${cy + ly + 2} ${cx},${cy + ly + 2} C${cx - lx * k},${cy + ly + 2} ${cx - lx},${cy + ly * k} ${cx - lx},${cy} Z`;
    const teethH = Math.max(0, h * teeth);
    body = `
  <defs><clipPath id="o"><path d="${open}"/></clipPath></defs>
  <path d="${outer}" fill="${LIP}"/>
  <path d="${open}" fill="${INSIDE}"/>
  <g clip-path="url(#o)">
    <rect x="${cx - ox}" y="${cy - oy}" width="${2 * ox}" height="${teethH}" fill="${TEETH}"/>
    <ellipse cx="${cx}" cy="${cy + oy}" rx="${ox * 0.7}" ry="${Math.max(2, oy * 0.45)}" fill="${TONGUE}"/>
  </g>`;
  }
  return `<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 200 120" width="200" height="120">
  <title>${title}</title>${body}
</svg>
`;
}

/** name → SVG text: key-0/1/2 and the viseme shapes. */
export function mouthImages() {
  return {
    // Key images (PROTOCOL.md §mouth `key`): closed, partly open, open.
    "key-0": mouth({ w: 110, h: 0, title: "key 0: closed" }),
    "key-1": mouth({ w: 118, h: 26, teeth: 0.35, title: "key 1: partly open" }),
    "key-2": mouth({ w: 112, h: 62, teeth: 0.22, title: "key 2: open" }),
    // Viseme shapes.
    closed: mouth({ w: 110, h: 0, title: "closed (m b p)" }),
    strongly_spread: mouth({ w: 160, h: 40, teeth: 0.4, title: "strongly spread (ee)" }),
    spread: mouth({ w: 138, h: 44, teeth: 0.3, title: "spread (eh, a)" }),
    tightly_spread: mouth({ w: 146, h: 14, teeth: 0.9, title: "tightly spread (s, t, i)" }),
    neutral: mouth({ w: 116, h: 40, teeth: 0.25, title: "neutral (ah, uh)" }),
    strongly_rounded: mouth({ w: 76, h: 64, teeth: 0.1, round: 1, title: "strongly rounded (oh, aw)" }),
    rounded: mouth({ w: 80, h: 44, teeth: 0.15, round: 0.8, title: "rounded (o)" }),
    tightly_rounded: mouth({ w: 56, h: 26, teeth: 0, round: 1, title: "tightly rounded (oo, w)" }),
    silent: mouth({ w: 96, h: 0, title: "silent (rest)" }),
  };
}

/** The character's face, drawn without a mouth (the mouth image sits on top). */
export function faceSvg() {
  return `<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 400 440" width="400" height="440">
  <title>lipstream character</title>
  <path d="M70,190 C60,70 150,20 205,22 C290,24 350,90 335,190 Z" fill="#3d2b26"/>
  <ellipse cx="200" cy="240" rx="140" ry="170" fill="#f2c9a5"/>
  <ellipse cx="58" cy="250" rx="20" ry="34" fill="#eab894"/>
  <ellipse cx="342" cy="250" rx="20" ry="34" fill="#eab894"/>
  <path d="M62,170 C80,80 160,60 210,70 C260,60 330,100 338,175 C300,120 250,105 200,110 C150,105 100,120 62,170 Z" fill="#3d2b26"/>
  <ellipse cx="145" cy="215" rx="26" ry="20" fill="#fff"/>
  <ellipse cx="255" cy="215" rx="26" ry="20" fill="#fff"/>
  <circle cx="148" cy="218" r="11" fill="#3a6b8c"/>
  <circle cx="252" cy="218" r="11" fill="#3a6b8c"/>
  <circle cx="150" cy="216" r="5" fill="#111"/>
  <circle cx="254" cy="216" r="5" fill="#111"/>
  <path d="M112,182 Q145,166 176,180" stroke="#3d2b26" stroke-width="7" fill="none" stroke-linecap="round"/>
  <path d="M224,180 Q255,166 288,182" stroke="#3d2b26" stroke-width="7" fill="none" stroke-linecap="round"/>
  <path d="M200,230 Q190,275 182,285 Q200,294 218,285" stroke="#c98f6d" stroke-width="5" fill="none" stroke-linecap="round"/>
  <ellipse cx="118" cy="290" rx="24" ry="14" fill="#f0a79a" opacity="0.45"/>
  <ellipse cx="282" cy="290" rx="24" ry="14" fill="#f0a79a" opacity="0.45"/>
</svg>
`;
}
