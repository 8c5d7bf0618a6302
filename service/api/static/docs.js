// /docs: Swagger UI over this server's /openapi.json, from the vendored bundle (no CDN, no inline
// script: the page runs under the same self-only CSP as the dashboard).
window.ui = SwaggerUIBundle({
  url: "/openapi.json",
  dom_id: "#swagger-ui",
  deepLinking: true,
  validatorUrl: null, // no badge fetched from an outside validator
  presets: [SwaggerUIBundle.presets.apis],
  layout: "BaseLayout",
});
