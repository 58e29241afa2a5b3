// The gallery: open any world seed / drive.
const form = document.getElementById("seed-form");
const seed = document.getElementById("seed-input");
const clip = document.getElementById("clip-input");

form.addEventListener("submit", (e) => {
  e.preventDefault();
  const s = Math.max(0, Math.floor(+seed.value || 0));
  const c = Math.max(0, Math.floor(+clip.value || 0));
  location.href = `/scene/w${s}-c${c}`;
});
document.getElementById("random-seed").addEventListener("click", () => {
  seed.value = String(Math.floor(Math.random() * 1e6));
  form.requestSubmit();
});
