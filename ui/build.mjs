// Builds the live view into dist/ (the server embeds dist/ with include_bytes!):
// one bundled, minified script and style sheet, and the page. The output depends only
// on the sources and the locked packages, so a rebuild of an unchanged tree is the same
// bytes (scripts/test checks it against the committed dist/).
import { build } from "esbuild";
import { copyFile, mkdir } from "node:fs/promises";

await mkdir("dist", { recursive: true });
await build({
  entryPoints: { app: "src/app.js" },
  bundle: true,
  minify: true,
  format: "esm",
  target: "es2020",
  outdir: "dist",
  legalComments: "eof",
  logLevel: "warning",
});
await copyFile("src/index.html", "dist/index.html");
