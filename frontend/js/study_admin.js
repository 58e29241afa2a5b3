// The admin's study page: follow the stimuli job's progress (polling the admin API)
// and copy links. The page reloads once when the clips are ready, to show the preview.

const gen = document.getElementById("generation");

document.querySelectorAll("[data-copy]").forEach((b) =>
  b.addEventListener("click", async () => {
    const input = document.querySelector(b.dataset.copy);
    input.select();
    try {
      await navigator.clipboard.writeText(input.value);
      b.textContent = "Copied";
    } catch {
      document.execCommand && document.execCommand("copy");
    }
    setTimeout(() => (b.textContent = "Copy"), 1500);
  }),
);

async function poll() {
  const id = gen.dataset.study;
  try {
    const r = await fetch(`/study/api/admin/${id}`, { headers: { accept: "application/json" }, cache: "no-store" });
    if (!r.ok) throw new Error(`HTTP ${r.status}`);
    const s = await r.json();
    const bar = document.getElementById("gen-progress");
    bar.max = s.stimuli_total;
    bar.value = s.stimuli_done;
    document.getElementById("gen-count").textContent = `${s.stimuli_done} / ${s.stimuli_total}`;
    document.getElementById("gen-activity").textContent = s.activity ? ` · ${s.activity}` : "";
    const pill = document.getElementById("gen-status");
    pill.textContent = s.status;
    pill.className = `status-pill ${s.status}`;
    if (s.status !== "generating") {
      if (gen.dataset.status === "generating") location.reload();
      return;
    }
  } catch (e) {
    document.getElementById("gen-activity").textContent = ` · cannot reach the server (${e.message}); retrying`;
  }
  setTimeout(poll, 1000);
}

if (gen && gen.dataset.status === "generating") poll();
