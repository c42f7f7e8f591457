//! `pthink serve`: the HTTP service.

use super::{bundled_model, BUNDLED_MODEL};
use crate::ServeArgs;
use anyhow::{bail, Context, Result};
use pthink_runtime::{Agent, ModelDir};
use std::path::PathBuf;
use std::sync::Arc;

pub(crate) fn serve(args: ServeArgs) -> Result<()> {
    let dir = args
        .load
        .model
        .clone()
        .or_else(bundled_model)
        .unwrap_or_else(|| PathBuf::from(BUNDLED_MODEL));
    if ModelDir::open(&dir).is_err() {
        bail!(
            "no model at {} (pass --model DIR: a directory from `pthink export` or `pthink init`)",
            dir.display()
        );
    }
    let mut agent = Agent::load_on(&dir, args.load.precision, &args.load.device.device)
        .with_context(|| format!("loading the model in {}", dir.display()))?;
    args.step.apply(&mut agent.options);
    let limits = pthink_server::Limits {
        workers: args.workers.max(1),
        queue: args.queue,
        max_sessions: args.max_sessions.max(1),
        max_cache_bytes: args.max_cache_mib << 20,
        ttl: std::time::Duration::from_secs(args.ttl_secs),
        request_timeout: std::time::Duration::from_secs(args.timeout_secs),
        body_limit: args.body_limit_mib << 20,
    };
    let mut state = pthink_server::AppState::new(Arc::new(agent), limits, args.api_key.clone());
    if let Some(web) = &args.web {
        if !web.join("index.html").exists() {
            bail!("--web {}: no index.html there", web.display());
        }
        if !web.join("pkg").exists() {
            bail!(
                "--web {}: no pkg/ (the wasm build); run `bash wasm/build.sh` first",
                web.display()
            );
        }
        state = state.with_web(web);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&args.addr)
            .await
            .with_context(|| format!("binding {}", args.addr))?;
        eprintln!(
            "pthink serve: {} ({}) on http://{}{}",
            dir.display(),
            args.load.precision,
            listener.local_addr()?,
            if args.api_key.is_some() {
                " (bearer token required)"
            } else {
                ""
            }
        );
        if let Some(web) = &args.web {
            eprintln!(
                "browser demo: http://{}/ (static files of {})",
                listener.local_addr()?,
                web.display()
            );
        }
        let shutdown = async {
            #[cfg(unix)]
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(mut term) => {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
            #[cfg(not(unix))]
            let _ = tokio::signal::ctrl_c().await;
            eprintln!("shutting down: draining requests in flight");
        };
        pthink_server::serve(listener, state, shutdown).await?;
        Ok(())
    })
}
