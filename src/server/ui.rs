//! The live view's page (`/ui/`): the static files that `ui/` builds with npm
//! (`ui/dist/`), embedded in the binary, so that the page needs no network, no CDN and
//! no files beside the server. They hold no data: the page asks the API for it, with
//! the caller's own credentials.

use axum::extract::Path;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Redirect, Response};

/// The built files: name, content type, bytes.
const FILES: &[(&str, &str, &[u8])] = &[
    (
        "index.html",
        "text/html; charset=utf-8",
        include_bytes!("../../ui/dist/index.html"),
    ),
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../ui/dist/app.js"),
    ),
    (
        "app.css",
        "text/css; charset=utf-8",
        include_bytes!("../../ui/dist/app.css"),
    ),
];

/// Only the page's own files, its own API and inline images (the canvas) load: no
/// script from elsewhere runs even if some text of a vehicle's got into the page.
const POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
                      connect-src 'self'; img-src 'self' data:; base-uri 'none'; \
                      form-action 'none'; frame-ancestors 'none'";

fn file(name: &str) -> Response {
    let Some((_, kind, bytes)) = FILES.iter().find(|(n, _, _)| *n == name) else {
        return super::rest::ApiError(
            StatusCode::NOT_FOUND,
            "path".into(),
            "no such file of the live view".into(),
        )
        .into_response();
    };
    let mut res = (*bytes).into_response();
    let h = res.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(kind));
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(POLICY),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    // the names do not change between builds: ask each time (a 304 is not worth it)
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    res
}

/// `GET /ui`: to `/ui/`, where the page's relative links resolve.
pub(super) async fn root() -> Redirect {
    Redirect::permanent("/ui/")
}

/// `GET /ui/`.
pub(super) async fn index() -> Response {
    file("index.html")
}

/// `GET /ui/{file}`.
pub(super) async fn asset(Path(name): Path<String>) -> Response {
    file(&name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_file_is_built_and_the_page_loads_only_its_own() {
        for (name, _, bytes) in FILES {
            assert!(
                !bytes.is_empty(),
                "{name} is empty: build ui/ (npm run build)"
            );
        }
        let html = std::str::from_utf8(FILES[0].2).expect("utf-8");
        assert!(html.contains("app.js") && html.contains("app.css"));
        for (name, _, bytes) in FILES {
            let text = String::from_utf8_lossy(bytes);
            for far in ["http://", "https://", "//cdn"] {
                // the only absolute addresses allowed are the SVG and XHTML namespaces
                let bad = text
                    .match_indices(far)
                    .map(|(i, _)| text[i..].chars().take(40).collect::<String>())
                    .find(|s| !s.starts_with("http://www.w3.org/"));
                assert!(bad.is_none(), "{name} reaches out: {bad:?}");
            }
        }
    }
}
