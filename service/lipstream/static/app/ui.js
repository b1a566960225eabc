// Small DOM helpers shared by the demo (/) and the director console (/director).

/** "strongly_rounded" → "strongly rounded": names as labels. */
export const label = (name) => String(name).replaceAll("_", " ");

/**
 * Fill `table` with one row per key of `obj`. Values are shown as text people read:
 * arrays as "a, b, c"; objects (a session's `tuning`) as a wrapped list of name/value
 * pairs, never one long JSON line or "[object Object]".
 */
export function kv(table, obj) {
  table.replaceChildren();
  for (const [k, v] of Object.entries(obj)) {
    const tr = table.insertRow();
    tr.dataset.key = k;
    tr.insertCell().textContent = k;
    const cell = tr.insertCell();
    if (v && typeof v === "object" && !Array.isArray(v)) {
      cell.append(pairs(v));
      cell.classList.add("nested");
    } else {
      cell.textContent = text(v);
    }
  }
}

function text(v) {
  if (Array.isArray(v)) return v.map(text).join(", ");
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : String(Number(v.toPrecision(6)));
  if (typeof v === "object") return JSON.stringify(v);
  return String(v);
}

/** An object as name/value pairs that wrap in their cell: `tau1 0.03  tau2 0.02 …`. */
function pairs(obj) {
  const list = document.createElement("span");
  list.className = "pairs";
  for (const [k, v] of Object.entries(obj)) {
    const pair = document.createElement("span");
    pair.className = "pair";
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = k;
    pair.append(name, " ", text(v));
    list.append(pair);
  }
  return list;
}
