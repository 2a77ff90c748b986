// The Policies page: the model library in lineage order, uploads and aliases.
import { $, el, short, api, showError } from "/static/ui.js";

export let policies = [];

export async function loadPolicies() {
  policies = (await api("/v1/policies?limit=200")).items;
  const byId = Object.fromEntries(policies.map((p) => [p.id, p]));
  // Lineage order: each Stage 1 parent followed by its children.
  const roots = policies.filter((p) => !p.parent_id || !byId[p.parent_id]);
  const ordered = [];
  const visit = (p, depth) => {
    ordered.push([p, depth]);
    policies.filter((c) => c.parent_id === p.id).forEach((c) => visit(c, depth + 1));
  };
  roots.forEach((r) => visit(r, 0));
  const body = $("#policy-table tbody");
  body.replaceChildren(
    ...ordered.map(([p, depth]) =>
      el("tr", { "data-policy": p.id },
        el("td", {}, `${"↳ ".repeat(depth)}${p.name}`),
        el("td", {}, p.stage),
        el("td", {}, p.objective || "–"),
        el("td", {}, p.parent_id ? (byId[p.parent_id] ? byId[p.parent_id].name : short(p.parent_id)) : "–"),
        el("td", {}, p.aliases.join(", ") || "–"),
        el("td", {}, p.observation.join("×")),
        el("td", {}, el("code", {}, short(p.id))),
        el("td", {}, el("a", { href: `/v1/policies/${p.id}/onnx` }, "download"))))
  );
  for (const sel of [$("#alias-policy"), $("#job-policy")]) {
    sel.replaceChildren(...policies.map((p) => el("option", { value: p.id }, `${p.name} (${short(p.id)})`)));
  }
}

$("#upload-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    const file = $("#upload-file").files[0];
    const name = encodeURIComponent($("#upload-name").value);
    await api(`/v1/policies?name=${name}`, { method: "POST", body: file, headers: { "Content-Type": "application/octet-stream" } });
    loadPolicies();
  } catch (e) {
    showError(e.message);
  }
});

$("#alias-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  try {
    await api(`/v1/aliases/${$("#alias-name").value}`, { method: "PUT", json: { policy: $("#alias-policy").value } });
    loadPolicies();
  } catch (e) {
    showError(e.message);
  }
});
