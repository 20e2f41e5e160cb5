// Stylesheets are bundled by esbuild (scripts/bundle.mjs); importing one has no value.
declare module "*.css";
